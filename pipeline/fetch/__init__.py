"""Getting the real datasets: the source registry, resumable verified downloads, safe
extraction, the ``clad-sources.lock`` and ``clad-data prepare`` (fetch + every stage)."""
