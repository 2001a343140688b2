"""`python -m train.make_dataset labelme`: hand-made labelme JSON round-trips into the VOC layout."""

import base64
import json

import cv2
import numpy as np
import pytest

from train import make_dataset
from train.datasets import voc_writer
from vitjax.classes import CLASS_ID, CLASS_NAMES


def write_annotation(folder, stem, shapes, embed=True, size=(48, 64)):
    h, w = size
    rgb = np.full((h, w, 3), 90, np.uint8)
    ok, png = cv2.imencode(".png", rgb)
    doc = {"version": "5.0.1", "flags": {}, "shapes": shapes, "imageHeight": h, "imageWidth": w}
    if embed:
        doc |= {"imagePath": f"{stem}.png", "imageData": base64.b64encode(png.tobytes()).decode()}
    else:
        cv2.imwrite(str(folder / f"{stem}.png"), rgb)
        doc |= {"imagePath": f"{stem}.png", "imageData": None}
    (folder / f"{stem}.json").write_text(json.dumps(doc))


def poly(label, pts, kind="polygon"):
    return {"label": label, "points": pts, "group_id": None, "shape_type": kind, "flags": {}}


SHAPES = [
    poly("white-lane", [[40, 0], [63, 0], [63, 47], [40, 47]]),  # right band
    poly("yellow-lane", [[0, 20], [10, 30]], "rectangle"),
    poly("duck", [[30, 10], [30, 14]], "circle"),  # radius 4 around (30, 10)
    poly("__ignore__", [[50, 40], [60, 40], [60, 46], [50, 46]]),  # drawn over the white band
]


def test_round_trip(tmp_path, capsys):
    src = tmp_path / "ann"
    src.mkdir()
    for i in range(10):
        write_annotation(src, f"frame{i:02d}", SHAPES, embed=i % 2 == 0)
    out = tmp_path / "voc"
    assert make_dataset.main(["labelme", "--in", str(src), "--out", str(out)]) == 0
    splits = {s: sorted(p.stem for p in (out / s / "JPEGImages").glob("*.jpg")) for s in voc_writer.SPLITS}
    assert [len(splits[s]) for s in voc_writer.SPLITS] == [7, 2, 1]
    assert sorted(sum(splits.values(), [])) == [f"frame{i:02d}" for i in range(10)]
    assert (out / "class_names.txt").read_text().split() == list(CLASS_NAMES)
    split, stem = "train", splits["train"][0]
    label = np.load(out / split / "SegmentationClass" / f"{stem}.npy")
    assert label.dtype == np.int8 and label.shape == (48, 64)
    assert label[5, 50] == CLASS_ID["white-lane"]
    assert label[25, 5] == CLASS_ID["yellow-lane"]
    assert label[10, 30] == CLASS_ID["duck"] and label[10, 36] == 0
    assert label[43, 55] == -1  # the later __ignore__ polygon wins
    assert label[5, 20] == 0
    assert (label == CLASS_ID["duck"]).sum() == pytest.approx(np.pi * 16, rel=0.35)
    png = cv2.cvtColor(cv2.imread(str(out / split / "SegmentationClassPNG" / f"{stem}.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(png[5, 50], voc_writer.voc_colormap()[CLASS_ID["white-lane"]])
    for sub in ("SegmentationClassVisualization", "JPEGImages"):
        assert (out / split / sub / f"{stem}.jpg").is_file()
    assert (out / "contact_sheet.png").is_file()
    assert "contact sheet" in capsys.readouterr().out


def test_unknown_labels_are_named_and_nothing_is_written(tmp_path, capsys):
    src = tmp_path / "ann"
    src.mkdir()
    write_annotation(src, "a", SHAPES + [poly("traffic-cone", [[0, 0], [5, 0], [5, 5]])])
    write_annotation(src, "b", [poly("Duck", [[0, 0], [5, 0], [5, 5]])])
    out = tmp_path / "voc"
    assert make_dataset.main(["labelme", "--in", str(src), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "'Duck' in b.json" in err and "'traffic-cone' in a.json" in err
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == ["ann"]


def test_empty_folder_and_existing_out(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert make_dataset.main(["labelme", "--in", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no labelme .json files" in capsys.readouterr().err
    (tmp_path / "o").mkdir()
    assert make_dataset.main(["labelme", "--in", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "already exists; pass --overwrite" in capsys.readouterr().err


def test_split_is_seeded_70_15_15():
    names = voc_writer.split_of(100, seed=42)
    assert [names.count(s) for s in voc_writer.SPLITS] == [70, 15, 15]
    assert names == voc_writer.split_of(100, seed=42) and names != voc_writer.split_of(100, seed=1)
