"""The HSV line-detection baseline (nav/closedloop/hsv_baseline.py): masks, patch class map, steering, simulator
frames (its detection measured by nav/closedloop/hsv_check.py).

Run from the repo root:  /work/venv/bin/python -m pytest -q tests/test_hsv_baseline.py
The simulator tests need the simulator venv (`bash sim/setup.sh`); without it they skip, saying so.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from nav.closedloop import hsv_baseline as hb
from nav.closedloop import hsv_check
from sim import client as simclient

needs_sim = pytest.mark.skipif(not simclient.available(),
                               reason="simulator venv missing: run `bash sim/setup.sh`")
BG, YELLOW, WHITE = 0, 1, 2


def hsv_colour(h, s, v):
    """One OpenCV-HSV colour (H 0..180) as an RGB uint8 triple."""
    return cv2.cvtColor(np.uint8([[[h, s, v]]]), cv2.COLOR_HSV2RGB)[0, 0]


def road(size=240):
    """(size, size, 3) dark asphalt (H 0, S 0, V 60: neither range)."""
    return np.full((size, size, 3), 60, np.uint8)


def test_dt_core_ranges_are_dt_cores():
    assert hb.RANGES["dt-core"] == {"white-lane": ((0, 0, 150), (180, 100, 255)),
                                    "yellow-lane": ((25, 140, 100), (45, 255, 255))}


def test_pixel_masks_follow_the_ranges():
    img = np.stack([hsv_colour(30, 200, 200), hsv_colour(30, 120, 200), hsv_colour(0, 20, 220),
                    hsv_colour(0, 20, 120), hsv_colour(15, 200, 200)])[None]  # (1, 5, 3)
    dt, sim = hb.pixel_masks(img, "dt-core"), hb.pixel_masks(img, "sim")
    assert dt["yellow-lane"][0].tolist() == [True, False, False, False, False]
    assert sim["yellow-lane"][0].tolist() == [True, True, False, False, False]  # S >= 80 in the sim variant
    assert dt["white-lane"][0].tolist() == [False, False, True, False, False]


def test_patch_is_a_line_when_enough_of_its_pixels_are():
    img = road()
    img[:, 16:24] = hsv_colour(30, 200, 200)  # one full patch column of yellow (patch col 2)
    img[:, 200:202] = hsv_colour(0, 10, 230)  # 2 of 8 pixel columns white (25 %): patch col 25
    img[:, 100:101] = hsv_colour(0, 10, 230)  # 1 of 8 (12.5 %): too little
    cmap = hb.class_map(img, 240)
    assert cmap.shape == (30, 30) and cmap.dtype == np.int32
    assert set(np.nonzero(cmap == YELLOW)[1]) == {2}
    assert set(np.nonzero(cmap == WHITE)[1]) == {25}
    assert (cmap[:, 12] == BG).all()
    assert hb.class_map(img, 240, min_fraction=0.1)[0, 12] == WHITE


def test_class_map_resizes_any_frame():
    img = np.full((120, 160, 3), 60, np.uint8)
    img[:, 80:] = hsv_colour(0, 10, 230)
    cmap = hb.class_map(img, 480)
    assert cmap.shape == (60, 60)
    assert (cmap[:, 31:] == WHITE).all() and (cmap[:, :29] == BG).all()


def test_policy_steers_away_from_lines_through_the_shared_controller():
    pol = hb.HsvPolicy(task="lane", resolution=240)
    right = road()
    right[150:, 180:200] = hsv_colour(0, 10, 230)  # white on the right, low in the image
    v, omega, out = pol(right)
    assert v == pytest.approx(0.22) and omega > 0  # turns left, away from it
    assert out["right_energy"] > 0 and out["left_energy"] == 0 and out["class_map"].shape == (30, 30)
    left = road()
    left[150:, 40:60] = hsv_colour(30, 200, 200)  # yellow on the left
    v, omega, _ = pol(left)
    assert omega < 0
    top = road()
    top[:100, 180:200] = hsv_colour(0, 10, 230)  # above the region of interest: ignored
    assert pol(top)[1] == 0.0
    assert all(math.isfinite(x) for x in pol(road())[:2])


def test_policy_rejects_bad_settings():
    with pytest.raises(ValueError, match="ranges"):
        hb.HsvPolicy(ranges="nope")
    with pytest.raises(ValueError, match="multiple of 8"):
        hb.HsvPolicy(resolution=100)


def test_patch_labels_use_the_same_rule():
    lab = np.zeros((240, 240), np.uint8)
    lab[:, 16:24] = YELLOW
    lab[:, 200:201] = WHITE  # 12.5 % of a patch: not a line
    truth = hb.patch_labels(lab, 240)
    assert set(np.nonzero(truth == YELLOW)[1]) == {2} and not (truth == WHITE).any()


@needs_sim
def test_detected_line_patches_overlap_the_simulators_labels():
    """On simulator frames, with the simulator's own labels as the truth: dt-core's white range finds the
    white line patches; its yellow range finds part of the yellow dashes (dull far dashes have S < 140),
    and the sim-tuned variant finds more. Measured (12 poses, 320x240, R 480): white patch recall 1.00,
    yellow 0.67 (dt-core) / 0.93 (sim)."""
    with simclient.SimClient("vitjax_loop", 320, 240) as sim:
        result = {r: hsv_check.check(r, resolution=240, poses=4, sim=sim) for r in ("dt-core", "sim")}
    white = result["dt-core"]["white-lane"]
    assert white["patch_recall"] > 0.9 and white["patch_precision"] > 0.5
    yellow, yellow_sim = result["dt-core"]["yellow-lane"], result["sim"]["yellow-lane"]
    assert 0.3 < yellow["patch_recall"] < yellow_sim["patch_recall"]
    assert yellow_sim["patch_recall"] > 0.75
    assert yellow["patch_precision"] > 0.05  # low: grass passes the yellow range (see the module doc)
