"""Unlabelled frames for self-supervised pretraining: a folder of images and/or videos, or one video file.

    frames = read_frames("data/duckietown_sim/train/JPEGImages")     # [(H, W, 3) uint8 RGB, ...]
    frames = read_frames("logs/drive.mp4", video_every=10)          # every 10th frame of the video

A folder is read in name order (images and videos alike; subfolders are not entered); a video keeps every
`video_every`-th frame (OpenCV's decoder). Frames keep their size: the multi-crop resizes every crop. Unlabelled
simulator rollouts: render them with `python -m train.make_dataset sim --out DIR` and pass DIR/train/JPEGImages.
Every problem (missing path, no frames, an unreadable file) is one FrameSourceError line naming it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from train.datasets import voc

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")


class FrameSourceError(ValueError):
    """Frames that cannot be read; the message is one line."""


def _image(path: Path) -> np.ndarray:
    """One image, checked whole as the labelled datasets' are (voc.decode_image: a truncated JPEG is refused, not
    decoded into a grey-filled frame)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise FrameSourceError(f"--frames: cannot read image {path} ({e.strerror or type(e).__name__})") from None
    bgr, problem = voc.decode_image(data)
    if bgr is None:
        raise FrameSourceError(f"--frames: cannot read image {path} (damaged or not an image): {problem}")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _video(path: Path, every: int) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise FrameSourceError(f"--frames: cannot open video {path}")
        frames, index = [], 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            if index % every == 0:
                frames.append(np.ascontiguousarray(bgr[:, :, ::-1]))
            index += 1
    finally:
        cap.release()
    if not frames:
        raise FrameSourceError(f"--frames: video {path} holds no readable frame")
    return frames


def read_frames(source, video_every: int = 10) -> list[np.ndarray]:
    """Every frame of `source` (module docstring), RGB uint8 (H, W, 3)."""
    path = Path(source)
    if not path.exists():
        raise FrameSourceError(f"--frames {source}: no such file or directory")
    if path.is_file():
        if path.suffix.lower() not in VIDEO_SUFFIXES:
            raise FrameSourceError(f"--frames {source}: not a folder or a video ({', '.join(VIDEO_SUFFIXES)})")
        return _video(path, video_every)
    files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES + VIDEO_SUFFIXES)
    if not files:
        raise FrameSourceError(f"--frames {source}: no images ({', '.join(IMAGE_SUFFIXES)}) or videos in the folder")
    frames = []
    for f in files:
        frames += _video(f, video_every) if f.suffix.lower() in VIDEO_SUFFIXES else [_image(f)]
    return frames
