"""Unlabelled simulator rollouts made on the fly for `python -m train.pretrain --frames sim:N`.

    python -m train.pretrain --frames sim:600 --init random --preset cpu --out runs/dino_sim

`sim:N` (or `sim`, DEFAULT_FRAMES) renders N camera frames with domain randomisation (lighting, textures, camera
pose per episode) at the poses of `train.make_dataset sim --poses drift` (train/datasets/sim_dataset.py), frame i on map
SIM_MAPS[i % 2], with the run's --seed, into RUN/sim_frames/ (JPEG quality 95, as make_dataset writes; no labels are
kept). The folder is written whole (a temporary name, then renamed) and reused on --resume, so a resumed run
reads the very frames the killed one did. Needs the simulator (`bash sim/setup.sh` once).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2

from train.pretrain.frames import FrameSourceError
from train.datasets import sim_dataset
from train.datasets.voc_writer import JPEG_QUALITY

PREFIX = "sim"
DEFAULT_FRAMES = 600
HEIGHT = 480  # the robot camera's 640x480
FOLDER = "sim_frames"


def frame_count(spec: str) -> int | None:
    """N of `sim` / `sim:N`; None when `spec` is not a simulator source (a path)."""
    if spec != PREFIX and not spec.startswith(PREFIX + ":"):
        return None
    text = spec[len(PREFIX) + 1:] if ":" in spec else str(DEFAULT_FRAMES)
    if not text.isdigit() or int(text) < 1:
        raise FrameSourceError(f"--frames {spec}: the simulator source is sim or sim:N with N >= 1 frames")
    return int(text)


def ensure(spec: str, out: Path, seed: int) -> Path:
    """The folder of frames for `spec` in run directory `out`, rendered once (module docstring)."""
    n = frame_count(spec)
    dest = out / FOLDER
    if dest.is_dir():
        have = len([p for p in dest.iterdir() if p.suffix == ".jpg"])
        if have != n:
            raise FrameSourceError(f"{dest} holds {have} frames, not the {n} of --frames {spec} (edited?)")
        return dest
    tmp = out / f".{FOLDER}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)  # a killed render's leftovers (the run directory is locked to us)
    tmp.mkdir()
    try:
        frames = sim_dataset.render_frames(list(sim_dataset.SIM_MAPS), n, seed, HEIGHT, poses="drift")
        for _index, stem, rgb, _label in frames:
            if not cv2.imwrite(str(tmp / f"{stem}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
                raise FrameSourceError(f"cannot write {tmp / stem}.jpg")
        os.replace(tmp, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dest
