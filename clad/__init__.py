"""clad: train, evaluate and run CLAD (constrained latent action diffusion) on a clad store."""

__version__ = "0.1.0"
