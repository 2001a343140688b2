"""Datasets: VOC read/write, labelme and simulator import, augmentations, the loader. Imports no training code."""
