"""Weight conversion from PyTorch checkpoints: the only runtime user of torch."""
