"""Training: the stage loop, its helpers (EMA, learning rate, metrics log), DDP, resume and checkpoints."""
