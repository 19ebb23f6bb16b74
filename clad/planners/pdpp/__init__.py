"""PDPP: CLAD's diffusion model without the constraint branch (docs/planners/pdpp.md)."""
