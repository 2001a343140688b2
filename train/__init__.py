"""Training: datasets, augmentations, optimisers and the `train.run` CLI (to come)."""
