"""The diffusion parts the x0-predicting planners share: schedule, plan layout, temporal U-Net, task classifier, engine."""
