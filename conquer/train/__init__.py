"""Training: optimiser and schedule, the training loop, checkpoints."""
