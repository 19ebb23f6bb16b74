"""clad-data: ingest, window and featurise procedure-planning datasets into a versioned store."""

__version__ = "0.1.0"
