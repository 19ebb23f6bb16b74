"""CLAD: the VAE, the task classifier and the constrained diffusion model (docs/planners/clad.md)."""
