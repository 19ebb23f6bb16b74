"""Dataset readers. Importing this package registers every reader (``base.register`` on import)."""

from pipeline.sources import coin, crosstask, fmb, niv  # noqa: F401  (they register themselves)
