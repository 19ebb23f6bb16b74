"""clad-eval's library: metrics, intervals, the untrained baselines and the report."""
