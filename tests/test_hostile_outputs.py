"""Hostile outputs and inputs: an overwrite never destroys an input, a foreign directory or the working directory;
leftovers of killed writes are cleaned on the next write (only ours, never a live writer's); missing torch and
malformed labelme shapes are one line. Every refusal: exit 2, one line on stderr without a traceback, and the
whole tree under tmp_path byte for byte as it was."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from train import make_dataset
from vitjax import heads, segmenter, vit
from vitjax.atomic_dir import atomic_directory

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}


# ---------------------------------------------------------------- helpers


def tree(root: Path) -> dict[str, str]:
    """Every path under root -> its content hash ("dir" for directories, the target for links)."""
    found = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath, name)
            rel = str(p.relative_to(root))
            if p.is_symlink():
                found[rel] = "link:" + os.readlink(p)
            elif p.is_dir():
                found[rel] = "dir"
            else:
                found[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return found


def call(main, argv) -> int:
    """A CLI's main in-process; argparse's own exits count as return codes."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 1


def assert_one_line_refusal(code, err, *fragments):
    assert code == 2, err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert "Traceback" not in err, err
    for f in fragments:
        assert f in err, err


def write_annotation(folder: Path, stem: str, shapes, size=(16, 16)):
    ok, png = cv2.imencode(".png", np.full((*size, 3), 90, np.uint8))
    doc = {"version": "5.0.1", "flags": {}, "shapes": shapes, "imagePath": f"{stem}.png",
           "imageData": base64.b64encode(png.tobytes()).decode(), "imageHeight": size[0], "imageWidth": size[1]}
    (folder / f"{stem}.json").write_text(json.dumps(doc))


GOOD_SHAPE = {"label": "duck", "points": [[2, 2], [10, 2], [10, 10]], "shape_type": "polygon", "flags": {}}


@pytest.fixture()
def world(tmp_path, monkeypatch):
    """tmp_path/root/work is the working directory; annotations, a backbone and a dataset of ours lie around."""
    root = tmp_path / "root"
    work = root / "work"
    (work / "ckpt").mkdir(parents=True)
    (root / "notes.txt").write_text("the user's notes\n")
    (work / "keep.txt").write_text("keep me\n")
    ann = tmp_path / "ann"
    ann.mkdir()
    for i in range(3):
        write_annotation(ann, f"f{i}", [GOOD_SHAPE])
    (ann / "README.txt").write_text("my annotations\n")
    (tmp_path / "data" / "ann").mkdir(parents=True)
    write_annotation(tmp_path / "data" / "ann", "g0", [GOOD_SHAPE])
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("\\documentclass{article}\n")
    config = vit.ViTConfig(depth=1)
    vit.save(tmp_path / "backbone", vit.init(jax.random.key(0), config), config, {"file": "random"})
    assert make_dataset.main(["labelme", "--in", str(ann), "--out", str(tmp_path / "dataset")]) == 0
    (tmp_path / "empty").mkdir()
    monkeypatch.chdir(work)
    return tmp_path


@pytest.fixture()
def small_pth(world):
    """A valid 1-block DINO checkpoint inside the working directory (work/ckpt/x.pth)."""
    torch = pytest.importorskip("torch")
    from convert import dino_names

    sd = dino_names.to_dino(vit.init(jax.random.key(1), vit.ViTConfig(depth=1)))
    path = world / "root" / "work" / "ckpt" / "x.pth"
    torch.save({k: torch.tensor(v) for k, v in sd.items()}, path)
    return path


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


# ---------------------------------------------------------------- convert.dino_to_flax

DINO_REFUSALS = {
    # name: (--out relative to the working directory, overwrite, fragment of the message)
    "out-is-cwd": (".", True, "current directory"),
    "out-is-cwd-no-overwrite": (".", False, "current directory"),
    "out-is-parent-of-cwd": ("..", True, "current directory"),
    "out-is-the-checkpoint": ("ckpt/x.pth", True, "is the input --checkpoint"),
    "out-contains-the-checkpoint": ("ckpt", True, "contains the input --checkpoint"),
    "out-is-foreign-dir": ("../../foreign", True, "vitjax backbone"),
    "out-is-a-dataset-of-ours": ("../../dataset", True, "vitjax backbone"),
    "out-is-a-file": ("../notes.txt", True, "is a file"),
    "out-is-ours-plus-a-foreign-file": ("../../backbone", True, "stray.txt"),
    "out-is-a-symlink": ("link", True, "symbolic link"),
}


@pytest.mark.parametrize("case", sorted(DINO_REFUSALS))
def test_dino_to_flax_refuses_to_overwrite(case, world, small_pth, capsys):
    from convert import dino_to_flax

    out, overwrite, fragment = DINO_REFUSALS[case]
    if case == "out-is-ours-plus-a-foreign-file":
        (world / "backbone" / "stray.txt").write_text("mine\n")
    if case == "out-is-a-symlink":
        Path("link").symlink_to(world / "backbone")
    before = tree(world)
    argv = ["--checkpoint", "ckpt/x.pth", "--out", out] + (["--overwrite"] if overwrite else [])
    code = call(dino_to_flax.main, argv)
    assert_one_line_refusal(code, capsys.readouterr().err, "dino_to_flax: error: ", fragment)
    assert tree(world) == before


@pytest.mark.parametrize("target", ["empty", "backbone"])
def test_dino_to_flax_overwrites_empty_and_own_directories(target, world, small_pth):
    from convert import dino_to_flax

    assert call(dino_to_flax.main, ["--checkpoint", small_pth, "--out", world / target, "--overwrite"]) == 0
    assert vit.load(world / target)[1].depth == 1
    assert json.loads((world / target / "meta.json").read_text())["source"]["file"] == "x.pth"
    assert not [p for p in world.iterdir() if p.name.startswith(f".{target}.")]


def _without_torch(module, argv):
    code = (f"import sys; sys.modules['torch'] = None\nfrom {module} import main\n"
            f"sys.exit(main({[str(a) for a in argv]!r}))\n")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV)


def test_dino_to_flax_without_torch(world, small_pth):
    before = tree(world)
    proc = _without_torch("convert.dino_to_flax", ["--checkpoint", small_pth, "--out", world / "new"])
    assert_one_line_refusal(proc.returncode, proc.stderr, "needs torch: pip install -e '.[torch]'")
    assert tree(world) == before


# ---------------------------------------------------------------- convert.random_dino


def test_random_dino_without_torch(world):
    before = tree(world)
    proc = _without_torch("convert.random_dino", ["--out", world / "r.pth", "--depth", 1])
    assert_one_line_refusal(proc.returncode, proc.stderr, "random_dino: error: ",
                            "needs torch: pip install -e '.[torch]'")
    assert tree(world) == before


RANDOM_REFUSALS = {
    "existing-file-no-overwrite": ("../notes.txt", False, "already exists"),
    "foreign-file": ("../notes.txt", True, "convert.random_dino"),
    "real-checkpoint": ("ckpt/x.pth", True, "convert.random_dino"),
    "a-directory": ("../../backbone", True, "is a directory"),
    "cwd": (".", True, "current directory"),
}


@pytest.mark.parametrize("case", sorted(RANDOM_REFUSALS))
def test_random_dino_refuses_to_overwrite(case, world, small_pth, capsys):
    from convert import random_dino

    out, overwrite, fragment = RANDOM_REFUSALS[case]
    before = tree(world)
    code = call(random_dino.main, ["--out", out, "--depth", 1] + (["--overwrite"] if overwrite else []))
    assert_one_line_refusal(code, capsys.readouterr().err, "random_dino: error: ", fragment)
    assert tree(world) == before


def test_random_dino_replaces_its_own_stand_in(world):
    pytest.importorskip("torch")
    from convert import checkpoint_reader, random_dino

    out = world / "r.pth"
    assert call(random_dino.main, ["--out", out, "--depth", 1]) == 0
    first = out.read_bytes()
    assert call(random_dino.main, ["--out", out, "--depth", 2, "--seed", 1, "--overwrite"]) == 0
    assert out.read_bytes() != first
    assert checkpoint_reader.source_depth(checkpoint_reader.read(out)[0]) == 2
    assert sorted(p.name for p in world.iterdir() if p.name.startswith(".")) == []


# ---------------------------------------------------------------- train.make_dataset


LABELME_REFUSALS = {
    # name: (--in, --out, overwrite, fragment); paths relative to tmp_path/root/work
    "in-is-out": ("../../ann", "../../ann", True, "is the input --in"),
    "in-is-out-via-symlink": ("annlink", "../../ann", True, "is the input --in"),
    "out-inside-in": ("../../ann", "../../ann/voc", False, "lies inside the input --in"),
    "out-inside-in-overwrite": ("../../ann", "../../ann/voc", True, "lies inside the input --in"),
    "out-contains-in": ("../../data/ann", "../../data", True, "contains the input --in"),
    "out-is-cwd": ("../../ann", ".", True, "current directory"),
    "out-is-parent-of-cwd": ("../../ann", "..", True, "current directory"),
    "out-is-foreign-dir": ("../../ann", "../../foreign", True, "dataset"),
    "out-is-a-backbone-of-ours": ("../../ann", "../../backbone", True, "dataset"),
    "out-is-a-file": ("../../ann", "../notes.txt", True, "is a file"),
    "out-is-ours-plus-a-foreign-file": ("../../ann", "../../dataset", True, "stray.txt"),
}


@pytest.mark.parametrize("case", sorted(LABELME_REFUSALS))
def test_make_dataset_labelme_refuses_to_overwrite(case, world, capsys):
    in_dir, out, overwrite, fragment = LABELME_REFUSALS[case]
    if case == "in-is-out-via-symlink":
        Path("annlink").symlink_to(world / "ann")
    if case == "out-is-ours-plus-a-foreign-file":
        (world / "dataset" / "stray.txt").write_text("mine\n")
    before = tree(world)
    argv = ["labelme", "--in", in_dir, "--out", out] + (["--overwrite"] if overwrite else [])
    code = call(make_dataset.main, argv)
    assert_one_line_refusal(code, capsys.readouterr().err, "make_dataset: error: ", fragment)
    assert tree(world) == before


def test_make_dataset_refuses_to_replace_images_its_annotations_read(world, capsys):
    """An imagePath pointing into the output (here: an earlier dataset of ours) is an input as well."""
    src = world / "ann_outside"
    src.mkdir()
    image = next((world / "dataset").glob("*/JPEGImages/*.jpg"))
    write_annotation(src, "a", [GOOD_SHAPE])
    doc = json.loads((src / "a.json").read_text()) | {"imageData": None,
                                                      "imagePath": os.path.relpath(image, src)}
    (src / "a.json").write_text(json.dumps(doc))
    before = tree(world)
    code = call(make_dataset.main, ["labelme", "--in", src, "--out", world / "dataset", "--overwrite"])
    assert_one_line_refusal(code, capsys.readouterr().err, "contains the input imagePath of a.json")
    assert tree(world) == before


@pytest.mark.parametrize("target", ["empty", "dataset"])
def test_make_dataset_overwrites_empty_and_own_directories(target, world):
    old = tree(world / "ann")
    write_annotation(world / "ann", "f3", [GOOD_SHAPE])
    assert make_dataset.main(["labelme", "--in", str(world / "ann"), "--out", str(world / target), "--overwrite"]) == 0
    assert json.loads((world / target / "dataset.json").read_text())["n"] == 4
    assert {k: v for k, v in tree(world / "ann").items() if not k.startswith("f3")} == old


SIM_REFUSALS = {"out-is-cwd": (".", "current directory"), "out-is-foreign-dir": ("../../foreign", "dataset"),
                "out-is-a-backbone-of-ours": ("../../backbone", "dataset")}


@pytest.mark.parametrize("case", sorted(SIM_REFUSALS))
def test_make_dataset_sim_refuses_to_overwrite(case, world, capsys):
    """Refused before the simulator starts: needs no simulator."""
    out, fragment = SIM_REFUSALS[case]
    before = tree(world)
    argv = ["sim", "--out", out, "--n", 1, "--resolution", 48, "--overwrite"]
    code = call(make_dataset.main, argv)
    assert_one_line_refusal(code, capsys.readouterr().err, "make_dataset: error: ", fragment)
    assert tree(world) == before


# ---------------------------------------------------------------- store saves (library, not a CLI)


def _backbone():
    config = vit.ViTConfig(depth=1)
    return vit.init(jax.random.key(0), config), config


STORE_REFUSALS = {
    "backbone-over-foreign": lambda w, p, c: vit.save(w / "foreign", p, c, {}, overwrite=True),
    "backbone-over-cwd": lambda w, p, c: vit.save(Path("."), p, c, {}, overwrite=True),
    "backbone-over-dataset": lambda w, p, c: vit.save(w / "dataset", p, c, {}, overwrite=True),
    "segmenter-over-foreign": lambda w, p, c: _save_segmenter(w / "foreign"),
    "segmenter-over-backbone": lambda w, p, c: _save_segmenter(w / "backbone"),
}


def _save_segmenter(out):
    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("linear", 3))
    params = segmenter.init(jax.random.key(0), cfg)
    return segmenter.save(out, params, cfg, ("a", "b", "c"), 32, {})


@pytest.mark.parametrize("case", sorted(STORE_REFUSALS))
def test_store_save_refuses_foreign_directories(case, world):
    params, config = _backbone()
    before = tree(world)
    with pytest.raises(ValueError) as info:
        STORE_REFUSALS[case](world, params, config)
    assert "\n" not in str(info.value) and "refus" in str(info.value), info.value
    assert tree(world) == before


def test_segmenter_save_replaces_its_own_model(world):
    _save_segmenter(world / "run" / "model")
    _save_segmenter(world / "run" / "model")
    assert sorted(p.name for p in (world / "run").iterdir()) == ["model"]


# ---------------------------------------------------------------- leftovers of killed writes


def _labelme_to(world, out, *extra):
    return make_dataset.main(["labelme", "--in", str(world / "ann"), "--out", str(out), *extra])


def test_leftover_of_a_killed_write_is_cleaned_on_the_next_write(world):
    out = world / "killed"
    script = (
        "import os, signal, sys\nfrom vitjax.atomic_dir import atomic_directory\n"
        f"with atomic_directory({str(out)!r}) as tmp:\n"
        "    (tmp / 'half.txt').write_text('half')\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], env=ENV, capture_output=True)
    assert proc.returncode == -signal.SIGKILL
    left = [p.name for p in world.iterdir() if p.name.startswith(".killed.")]
    assert len(left) == 1 and left[0].endswith(".tmp"), left
    assert _labelme_to(world, out) == 0
    assert not [p.name for p in world.iterdir() if p.name.startswith(".killed.")]


def test_dead_writers_leftovers_are_cleaned(world):
    pid = dead_pid()
    for name in (f".dataset.{pid}.abcd_123.tmp", f".dataset.old-{pid}"):
        (world / name / "train").mkdir(parents=True)
        (world / name / "train" / "x.npy").write_bytes(b"half")
    assert _labelme_to(world, world / "dataset", "--overwrite") == 0
    assert sorted(p.name for p in world.iterdir() if p.name.startswith(".dataset.")) == []


def test_store_save_cleans_dead_writers_leftovers(world):
    pid = dead_pid()
    (world / f".backbone.{pid}.zz9abcde.tmp" / "params").mkdir(parents=True)
    params, config = _backbone()
    vit.save(world / "backbone", params, config, {}, overwrite=True)
    assert sorted(p.name for p in world.iterdir() if p.name.startswith(".backbone.")) == []


def test_legacy_leftovers_are_cleaned_only_when_old(world):
    """Leftovers named before the pid was part of the name: only removed once a day old."""
    old, fresh = world / ".dataset.abcdefgh.tmp", world / ".dataset.ijklmnop.tmp"
    for d in (old, fresh):
        (d / "train").mkdir(parents=True)
    two_days_ago = time.time() - 2 * 86400
    os.utime(old, (two_days_ago, two_days_ago))
    assert _labelme_to(world, world / "dataset", "--overwrite") == 0
    assert not old.exists() and fresh.is_dir()


def test_live_writers_and_lookalikes_are_kept(world):
    """A live pid, a lock held by a live process, and names that only look like ours are never touched."""
    pid = dead_pid()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    locked = world / f".dataset.{pid}.lockedxx.tmp"
    locked.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c",
         f"import fcntl, os, sys, time\nfd = os.open({str(locked)!r}, os.O_RDONLY)\n"
         "fcntl.flock(fd, fcntl.LOCK_EX)\nprint('locked', flush=True)\ntime.sleep(60)\n"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        (world / "target").mkdir()
        (world / "target" / "data.txt").write_text("linked data\n")
        keep = [
            f".dataset.{sleeper.pid}.abcdefgh.tmp", f".dataset.old-{sleeper.pid}",  # a live writer
            ".dataset.tmp", f".dataset.{pid}.tmp", f".dataset.{pid}.abcdefghi.tmp", f".dataset.{pid}.ABCDEFGH.tmp",
            f".datasetx.{pid}.abcdefgh.tmp", f"dataset.{pid}.abcdefgh.tmp", f".dataset.old-{pid}.bak",
            ".dataset.old-abc", f".other.{pid}.abcdefgh.tmp",
        ]
        for name in keep:
            (world / name).mkdir()
            (world / name / "f").write_text("x")
        (world / f".dataset.{pid}.symlink0.tmp").symlink_to(world / "target")
        before = {k: v for k, v in tree(world).items() if not k.startswith("dataset")}
        assert _labelme_to(world, world / "dataset", "--overwrite") == 0
        assert {k: v for k, v in tree(world).items() if not k.startswith("dataset")} == before
    finally:
        sleeper.kill()
        holder.kill()
        sleeper.wait()
        holder.wait()


def test_a_refused_write_cleans_nothing(world, capsys):
    pid = dead_pid()
    (world / f".foreign.{pid}.abcdefgh.tmp").mkdir()
    before = tree(world)
    code = _labelme_to(world, world / "foreign", "--overwrite")
    assert_one_line_refusal(code, capsys.readouterr().err, "make_dataset: error: ")
    assert tree(world) == before


def test_random_dino_cleans_dead_writers_temporary_files(world):
    pytest.importorskip("torch")
    from convert import random_dino

    pid = dead_pid()
    for name in (f".r.pth.{pid}.abcdefgh.tmp", f".r.pth.tmp-{pid}"):  # atomic_file's, and the name used before it
        (world / name).write_bytes(b"half a checkpoint")
    assert call(random_dino.main, ["--out", world / "r.pth", "--depth", 1]) == 0
    assert sorted(p.name for p in world.iterdir() if p.name.startswith(".r.pth")) == []


def test_an_output_that_appears_during_the_write_is_not_replaced(world):
    """The rule is checked again just before the rename: a long write gives others time to put files there."""
    out = world / "late"
    with pytest.raises(ValueError, match="already exists"):
        with atomic_directory(out) as tmp:
            (tmp / "x").write_text("ours")
            out.mkdir()
            (out / "theirs.txt").write_text("theirs\n")
    assert [p.name for p in out.iterdir()] == ["theirs.txt"]
    assert not [p for p in world.iterdir() if p.name.startswith(".late.")]


def test_atomic_directory_never_replaces_a_non_empty_directory_it_was_not_told_it_owns(world):
    before = tree(world)
    with pytest.raises(ValueError):
        with atomic_directory(world / "foreign", overwrite=True) as tmp:
            (tmp / "x").write_text("x")
    assert tree(world) == before


# ---------------------------------------------------------------- malformed labelme shapes

BAD_SHAPES = {
    "label-list": GOOD_SHAPE | {"label": ["duck"]},
    "label-null": GOOD_SHAPE | {"label": None},
    "label-number": GOOD_SHAPE | {"label": 3},
    "shape-string": "duck",
    "shape-list": [[2, 2], [10, 2], [10, 10]],
    "shape-null": None,
    "points-missing": {k: v for k, v in GOOD_SHAPE.items() if k != "points"},
    "points-null": GOOD_SHAPE | {"points": None},
    "points-empty": GOOD_SHAPE | {"points": []},
    "points-flat": GOOD_SHAPE | {"points": [2, 2]},
    "points-triples": GOOD_SHAPE | {"points": [[2, 2, 1], [10, 2, 1], [10, 10, 1]]},
    "points-strings": GOOD_SHAPE | {"points": [["a", "b"], ["c", "d"], ["e", "f"]]},
    "points-ragged": GOOD_SHAPE | {"points": [[2, 2], [10], [10, 10]]},
    "points-nan": GOOD_SHAPE | {"points": [[2, float("nan")], [10, 2], [10, 10]]},
    "points-bool": GOOD_SHAPE | {"points": [[True, False], [10, 2], [10, 10]]},
    "points-dict": GOOD_SHAPE | {"points": {"x": 1, "y": 2}},
}


@pytest.mark.parametrize("case", sorted(BAD_SHAPES))
def test_malformed_labelme_shape_is_one_line_naming_file_and_shape(case, world, capsys):
    src = world / "bad_ann"
    src.mkdir()
    write_annotation(src, "a", [GOOD_SHAPE])
    write_annotation(src, "b", [GOOD_SHAPE, BAD_SHAPES[case]])
    before = tree(world)
    code = call(make_dataset.main, ["labelme", "--in", src, "--out", world / "voc"])
    assert_one_line_refusal(code, capsys.readouterr().err, "make_dataset: error: ", "b.json shape 1")
    assert tree(world) == before
