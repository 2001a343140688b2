"""Training: datasets (simulator, labelme, VOC), augmentations, optimisers, jitted steps and the CLIs."""
