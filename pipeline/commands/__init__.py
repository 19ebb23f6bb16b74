"""Thin Click commands over the ``pipeline`` library, one module per command."""
