"""``clad-exp``: the paper's experiments as code, from a spec to Tables I-VI.

A spec (``specs/*.toml``, or a file) names datasets, horizons, methods with their recipes or
overrides, training seeds and the evaluation protocol (:mod:`.spec`). It expands into cells, one
trained run (or one baseline) each, keyed by a digest of its resolved config and the store's
windows (:mod:`.cells`); cells run as independent tasks, in local processes or on a
dask.distributed cluster (:mod:`.runner`); the report puts them in the paper's layout beside the
paper's published numbers (:mod:`.tables`, :mod:`.published`).
"""

MAX_CELLS = 500  # a grid larger than this runs only when asked (clad-exp run --yes)
