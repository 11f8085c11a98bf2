"""Training: the paper's losses, a resumable trainer and data-parallel (torchrun / DDP) training."""
