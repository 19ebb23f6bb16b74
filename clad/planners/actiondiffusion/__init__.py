"""ActionDiffusion: the attention U-Net and its action-embedding noise (docs/planners/actiondiffusion.md)."""
