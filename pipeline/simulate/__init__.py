"""Simulated datasets: the world (``world``), its CrossTask-format release (``crosstask``), FMB episodes (``fmb``)."""
