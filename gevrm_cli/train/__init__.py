"""Training stages: one common loop (trainer.py, `Trainer`; its `TrainConfig` in config.py) used by the VAE,
planner and policy stages."""
