"""Dataset readers. Importing this package registers every reader that is present."""

import importlib
import importlib.util

# one module per dataset; a reader registers itself with ``base.register`` on import
_READERS = ("crosstask", "coin", "niv", "fmb")

for _name in _READERS:
    if importlib.util.find_spec(f"pipeline.sources.{_name}") is not None:
        importlib.import_module(f"pipeline.sources.{_name}")
