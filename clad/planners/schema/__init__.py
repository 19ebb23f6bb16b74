"""SCHEMA: state changes matter, the non-diffusion baseline (docs/planners/schema.md)."""
