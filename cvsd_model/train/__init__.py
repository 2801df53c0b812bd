"""Training: one loop (trainer.py) that every stage configures (stage1.py, ...)."""
