"""The segmentation classes of the paper's Duckietown dataset, in labels.txt order.

labels.txt starts with `__ignore__` (id -1, never predicted) then these seven, ids 0..6. The VOC-style
`class_names.txt` written by labelme2voc (and by `train.make_dataset`) lists them from `_background_` on.
"""

IGNORE_NAME = "__ignore__"
IGNORE_ID = -1
CLASS_NAMES = ("_background_", "yellow-lane", "white-lane", "duckiebot", "sign", "duck", "hand")
CLASS_ID = {name: i for i, name in enumerate(CLASS_NAMES)}
