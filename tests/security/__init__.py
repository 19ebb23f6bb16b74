"""Hostile inputs: hand-built pickles, array files and checkpoints through the real CLIs."""
