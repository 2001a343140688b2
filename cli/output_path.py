"""Check an output file's path before the work that produces it starts, so a typo costs one line, not a run.

    check_writable(path, "--json")   -> the path, or ValueError("--json runs/x/out.json: no such directory runs/x")

A file output is writable when its directory exists and is writable and the path itself is not a directory.
Nothing is created: a check that made directories would leave debris behind a refused command.
"""

from __future__ import annotations

import os
from pathlib import Path


def check_writable(path, flag: str) -> Path:
    """`path` unchanged when a file can be written there; ValueError with one line naming `flag` otherwise."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise ValueError(f"{flag} {path}: is a directory")
    if not parent.is_dir():
        raise ValueError(f"{flag} {path}: no such directory {parent}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: directory {parent} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{flag} {path}: file is not writable")
    return path


def check_image_writable(path, flag: str) -> Path:
    """ValueError (one line naming `flag`) unless cv2.imwrite can write an image at `path`: a file extension OpenCV
    has a writer for, not a directory, and a writable directory (or the nearest existing one, where the caller
    makes the missing ones). Creates nothing; returns `path`."""
    import cv2  # only for the image writers: the other checks need no OpenCV

    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path}: is a directory")
    if not path.suffix:
        raise ValueError(f"{flag} {path}: no file extension; OpenCV picks the image format from it (.png, .jpg, ...)")
    if not cv2.haveImageWriter(str(path)):
        raise ValueError(f"{flag} {path}: OpenCV cannot write '{path.suffix}' images (use .png, .jpg, ...)")
    parent = path.parent if str(path.parent) else Path(".")
    while not parent.exists() and parent != parent.parent:  # where the missing directories would be made
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{flag} {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: directory {parent} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{flag} {path}: file is not writable")
    return path


IMAGE_MAGIC = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"BM", b"II*\x00", b"MM\x00*")  # PNG, JPEG, BMP, TIFF


def image_only(path) -> str | None:
    """The owner rule of an image output (vitjax/atomic_dir.py): an existing file is replaced only when it is an
    image (PNG, JPEG, BMP, TIFF or WebP by its first bytes, an earlier output), never another file."""
    with open(path, "rb") as f:
        head = f.read(12)
    if head.startswith(IMAGE_MAGIC) or (head[:4] == b"RIFF" and head[8:12] == b"WEBP"):
        return None
    return "is not an image file"
