"""The segmentation classes of the paper's Duckietown dataset, in labels.txt order.

labels.txt starts with `__ignore__` (id -1, never predicted) then these seven, ids 0..6. The VOC-style
`class_names.txt` written by labelme2voc (and by `train.make_dataset`) lists them from `_background_` on.
"""

import numpy as np

IGNORE_NAME = "__ignore__"
IGNORE_ID = -1
CLASS_NAMES = ("_background_", "yellow-lane", "white-lane", "duckiebot", "sign", "duck", "hand")
CLASS_ID = {name: i for i, name in enumerate(CLASS_NAMES)}
BACKGROUND_NAME = CLASS_NAMES[0]  # id 0; labelme2voc's class_names.txt always starts with it
IGNORE_COLOUR = (224, 224, 192)  # RGB of IGNORE_ID in label PNGs: VOC's "void", voc_colormap()[255]


def voc_colormap(n: int = 256) -> np.ndarray:
    """(n, 3) uint8 RGB, the PASCAL VOC palette labelme uses (bit-interleaved class id): the class colours of
    every label PNG, overlay and plot in the project."""
    cmap = np.zeros((n, 3), np.uint8)
    for i in range(n):
        c, r, g, b = i, 0, 0, 0
        for j in range(8):
            r |= ((c >> 0) & 1) << (7 - j)
            g |= ((c >> 1) & 1) << (7 - j)
            b |= ((c >> 2) & 1) << (7 - j)
            c >>= 3
        cmap[i] = (r, g, b)
    return cmap
