"""Training stages: one common loop (trainer.py) used by the VAE, planner and policy stages."""
