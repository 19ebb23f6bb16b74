"""Per-video features into the store: import released files (``importer``), safely (``safe_load``)."""
