"""KEPP: a step model, the procedure knowledge graph and a plan model (docs/planners/kepp.md)."""
