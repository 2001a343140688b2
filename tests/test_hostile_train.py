"""Hostile but ordinary use of `python -m train.run`: shared, moved, copied, damaged and full run directories.

Every case runs the real CLI in a subprocess at 32x32 with one block and asserts what a user sees: the exit code
(2 = refused, 0 = recovered), one line on stderr without a traceback, and that no file that was there before
changed (a hash of the directory tree before and after). Runs that recover must end with exactly the metrics of
an uninterrupted run (an epoch's data depends only on (seed, phase, epoch)).
"""

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from train.datasets import synthetic_voc

ROOT = Path(__file__).resolve().parents[1]
# --preset cpu with every size shrunk: 4 steps per epoch, 2 + 2 epochs, 16 steps in all (head 0-7, finetune 8-15)
TINY = ["--init", "random", "--preset", "cpu", "--blocks", "1", "--resolution", "32", "--epochs-head", "2",
        "--epochs-finetune", "2", "--epoch-size", "4", "--workers", "2"]
IN_FINETUNE_1 = 9  # --kill-at-step: head/1 and head/2 saved, finetune epoch 1 under way, no finetune checkpoint
IN_FINETUNE_2 = 13  # finetune/1 saved
QUALITY = ("train_loss", "val_loss", "val_macc", "val_miou", "val_f1", "val_acc")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return synthetic_voc.write(tmp_path_factory.mktemp("voc") / "voc", size=48,
                               counts=(("train", 4), ("val", 2), ("test", 2)))


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """The processes share XLA's persistent cache, so only the first one compiles."""
    cache = os.environ["JAX_COMPILATION_CACHE_DIR"]  # the suite's one cache (tests/conftest.py)
    return dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=cache,
                JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")


def _argv(*args):
    return [sys.executable, "-m", "train.run", *map(str, args)]


@pytest.fixture(scope="module")
def cli(env):
    return lambda *args: subprocess.run(_argv(*args), cwd=ROOT, env=env, capture_output=True, text=True,
                                        timeout=600)


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory, cli):
    """(metrics per epoch, test metrics) of the uninterrupted run every recovered run must reproduce."""
    out = tmp_path_factory.mktemp("ref") / "run"
    proc = cli("--data", data, "--out", out, *TINY)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return _quality(out), json.loads((out / "test_metrics.json").read_text())


def _quality(run_dir):
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [(r["phase"], r["epoch"]) + tuple(r[k] for k in QUALITY) for r in records]


def _same_as(run_dir, reference):
    assert _quality(run_dir) == reference[0]
    assert json.loads((run_dir / "test_metrics.json").read_text()) == reference[1]


def _tree(path) -> dict:
    """{relative path: sha256} of every file under `path`."""
    path = Path(path)
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def _lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.strip()]


def _refused(proc, message):
    """Exit 2 and exactly one line on stderr, the refusal, naming `message`."""
    lines = _lines(proc.stderr)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("train.run: error: ") and message in lines[0], lines
    return lines[0]


def _recovered(proc, *warnings):
    """Exit 0, no traceback, and exactly one `train.run: warning:` line per expected warning, in order (the
    --init random warning aside)."""
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and "Event loop is closed" not in proc.stderr, proc.stderr[-3000:]
    said = [line for line in _lines(proc.stderr) if line.startswith("train.run: warning:")
            and not line.startswith("train.run: warning: --init random")]  # the recipe's, not the recovery's
    assert len(said) == len(warnings), said
    for line, parts in zip(said, warnings):
        assert all(p in line for p in parts), (line, parts)
    return said


def _killed(cli, data, out, step):
    proc = cli("--data", data, "--out", out, *TINY, "--kill-at-step", step)
    assert proc.returncode == -9, proc.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def killed_copy(cli, data, tmp_path_factory):
    """copy(out, step): a copy at `out` of a run SIGKILLed at --kill-at-step `step`, killed once per step for the
    module (the cases that damage a killed run's files need its state, not a death of their own; a copy resumes
    as the original would: test_resume_of_a_copy_never_touches_the_original)."""
    killed = {}

    def copy(out, step):
        if step not in killed:
            killed[step] = _killed(cli, data, tmp_path_factory.mktemp("killed") / "run", step)
        shutil.copytree(killed[step], out, symlinks=True)
        return out

    return copy


def _refused_in_process(capfd, argv, message):
    """train.run's main in this process, refused (exit 2, one line naming `message`, fd 2 captured)."""
    from train import run as train_run

    capfd.readouterr()
    code = train_run.main([str(a) for a in argv])
    err = capfd.readouterr().err
    assert code == 2, err
    lines = _lines(err)
    assert len(lines) == 1 and lines[0].startswith("train.run: error: ") and message in lines[0], lines


def _kept(run_dir, phase):
    return sorted(int(p.name) for p in (run_dir / "checkpoints" / phase).iterdir() if p.name.isdigit())


def _damage(checkpoint: Path, how: str) -> str:
    """Truncate or overwrite with garbage the largest data file of an orbax checkpoint; returns its new hash."""
    target = max((p for p in checkpoint.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    size = target.stat().st_size
    if how == "truncate":
        with open(target, "r+b") as f:
            f.truncate(size // 3)
    else:
        target.write_bytes(np.random.default_rng(0).integers(0, 256, size, np.uint8).tobytes())
    return hashlib.sha256(target.read_bytes()).hexdigest()


# ---- one process per run directory ------------------------------------------------------------------------


def test_two_runs_started_together_one_trains_the_other_is_refused(data, tmp_path, env, reference):
    out = tmp_path / "shared"
    procs = [subprocess.Popen(_argv("--data", data, "--out", out, *TINY, "--seed", seed), cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for seed in (0, 1)]
    results = [(p, *p.communicate(timeout=600)) for p in procs]
    codes = sorted(p.returncode for p, _, _ in results)
    assert codes == [0, 2], [(p.returncode, err[-2000:]) for p, _, err in results]
    winner = next(i for i, (p, _, _) in enumerate(results) if p.returncode == 0)
    loser = results[1 - winner]
    line = _refused(subprocess.CompletedProcess(loser[0].args, 2, loser[1], loser[2]), str(out))
    assert f"is in use by another train.run (pid {results[winner][0].pid})" in line or "already holds a run" in line
    config = json.loads((out / "config.json").read_text())
    assert config["seed"] == winner  # the settings on record are those of the run that trained
    records = [(r["phase"], r["epoch"]) for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())]
    assert records == [("head", 1), ("head", 2), ("finetune", 1), ("finetune", 2)]  # every epoch once
    if winner == 0:
        _same_as(out, reference)


def _wait_until_settled(proc, out, timeout=120):
    """Until `out` holds config.json and its files stopped changing (the holder is training its long epoch)."""
    deadline, last = time.monotonic() + timeout, None
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        now = _tree(out) if (out / "config.json").is_file() else None
        if now is not None and now == last:
            return now
        last = now
        time.sleep(0.7)
    raise AssertionError(f"{out} never settled")


def test_a_live_run_refuses_a_second_run_and_a_resume_and_a_sigkill_frees_it(data, tmp_path, env, cli):
    out = tmp_path / "held"
    # an epoch of 100,000 steps: the holder is still in its first epoch when the others try
    holder = subprocess.Popen(_argv("--data", data, "--out", out, *TINY, "--epoch-size", 100_000), cwd=ROOT,
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        before = _wait_until_settled(holder, out)
        busy = f"{out} is in use by another train.run (pid {holder.pid})"
        _refused(cli("--data", data, "--out", out, *TINY, "--seed", 1), busy)
        _refused(cli("--out", out, "--resume"), busy)
        assert holder.poll() is None and _tree(out) == before
    finally:
        holder.kill()  # SIGKILL: no handler runs, the kernel closes the holder's files
        holder.communicate()
    assert holder.returncode == -9
    # the lock went with its holder: the next resume gets past it at once (and stops at the flag it refuses)
    _refused(cli("--out", out, "--resume", "--epochs-head", 5), "do not pass --epochs-head")
    assert _tree(out) == before


def test_resume_right_after_a_sigkill_and_after_mv_continues_the_moved_directory(data, tmp_path, cli, reference):
    first = _killed(cli, data, tmp_path / "A", IN_FINETUNE_1 - 4)  # died holding the lock
    proc = cli("--out", first, "--resume", "--kill-at-step", IN_FINETUNE_1)  # not refused: it trains, then dies
    assert proc.returncode == -9, proc.stderr[-3000:]
    moved = tmp_path / "B"
    first.rename(moved)  # mv A B
    _recovered(cli("--out", moved, "--resume"))
    assert not first.exists()  # nothing recreated where config.json says the run was created
    _same_as(moved, reference)
    model = json.loads((moved / "model" / "model.json").read_text())
    assert model["source"]["run"] == str(moved)


def test_resume_of_a_copy_never_touches_the_original(data, tmp_path, cli, killed_copy, reference):
    original = killed_copy(tmp_path / "A", IN_FINETUNE_2)
    copy = tmp_path / "B"
    subprocess.run(["cp", "-r", str(original), str(copy)], check=True)
    before = _tree(original)
    _recovered(cli("--out", copy, "--resume"))
    assert _tree(original) == before and not (original / "test_metrics.json").exists()
    _same_as(copy, reference)


# ---- damaged state on --resume ----------------------------------------------------------------------------


def test_a_torn_last_metrics_line_is_dropped_with_a_warning(data, tmp_path, cli, killed_copy, reference):
    out = killed_copy(tmp_path / "run", IN_FINETUNE_1)
    with open(out / "metrics.jsonl", "a") as f:
        f.write('{"phase": "finetune", "epoch": 1, "train_lo')  # a write cut short: no newline
    _recovered(cli("--out", out, "--resume"), ("metrics.jsonl", "line 3", "dropped"))
    _same_as(out, reference)


def test_a_corrupt_metrics_line_is_refused_naming_the_file_and_line(data, tmp_path, cli, killed_copy):
    out = killed_copy(tmp_path / "run", IN_FINETUNE_1)
    lines = (out / "metrics.jsonl").read_text().splitlines(keepends=True)
    (out / "metrics.jsonl").write_text(lines[0] + "{not json\n" + "".join(lines[1:]))
    before = _tree(out)
    _refused(cli("--out", out, "--resume"), f"{out / 'metrics.jsonl'} line 2")
    assert _tree(out) == before


def test_a_damaged_latest_checkpoint_falls_back_to_the_best_of_its_phase(data, tmp_path, cli, killed_copy, reference):
    out = killed_copy(tmp_path / "run", IN_FINETUNE_1)
    assert _kept(out, "head") == [1, 2]  # latest 2, best 1 (the first epoch to reach the best mAcc)
    damaged = _damage(out / "checkpoints" / "head" / "2", "truncate")
    _recovered(cli("--out", out, "--resume"), (f"{out / 'checkpoints' / 'head' / '2'}", "head epoch 1"))
    _same_as(out, reference)
    assert damaged in _tree(out).values()  # set aside, not deleted


def test_a_damaged_only_checkpoint_falls_back_to_the_previous_phase(data, tmp_path, cli, killed_copy, reference):
    out = killed_copy(tmp_path / "run", IN_FINETUNE_2)
    assert _kept(out, "finetune") == [1]
    damaged = _damage(out / "checkpoints" / "finetune" / "1", "garbage")
    _recovered(cli("--out", out, "--resume"), (f"{out / 'checkpoints' / 'finetune' / '1'}", "head epoch 1"))
    _same_as(out, reference)
    assert damaged in _tree(out).values()


def test_a_damaged_checkpoint_metadata_falls_back_without_orbax_printing_it(data, tmp_path, cli, killed_copy, reference):
    """orbax's _CHECKPOINT_METADATA (it holds the epoch's val mAcc) not JSON: that checkpoint counts as damaged,
    named in one warning; orbax's absl ERROR, which dumps the file's contents, is not printed."""
    out = killed_copy(tmp_path / "run", IN_FINETUNE_1)
    meta = out / "checkpoints" / "head" / "2" / "_CHECKPOINT_METADATA"
    assert meta.is_file()
    meta.write_bytes(b"secret contents, not JSON")
    proc = cli("--out", out, "--resume")
    _recovered(proc, (f"{out / 'checkpoints' / 'head' / '2'}", "_CHECKPOINT_METADATA is damaged", "head epoch 1"))
    assert "secret contents" not in proc.stderr and "absl" not in proc.stderr, proc.stderr[-2000:]
    _same_as(out, reference)


def test_no_intact_checkpoint_is_refused(data, tmp_path, cli, killed_copy):
    out = killed_copy(tmp_path / "run", IN_FINETUNE_1)
    for epoch in _kept(out, "head"):
        _damage(out / "checkpoints" / "head" / str(epoch), "garbage")
    before = _tree(out)
    _refused(cli("--out", out, "--resume"), "no intact checkpoint")
    assert _tree(out) == before


def test_a_damaged_or_edited_config_is_refused_naming_the_field(data, tmp_path, cli, killed_copy, capfd):
    out = killed_copy(tmp_path / "run", IN_FINETUNE_1)
    path = out / "config.json"
    text = path.read_text()
    config = json.loads(text)
    edits = {
        "truncated": (text[: len(text) // 2], "not valid JSON"),
        "not json": ("epochs_head = 2\n", "not valid JSON"),
        "a list": ("[]\n", "not a JSON object"),
        "unknown field": (json.dumps(config | {"lr_schedule": "cosine"}), "'lr_schedule'"),
        "missing field": (json.dumps({k: v for k, v in config.items() if k != "seed"}), "'seed'"),
        "wrong type": (json.dumps(config | {"epochs_head": "2"}), "'epochs_head'"),
        "bad choice": (json.dumps(config | {"head": "conv"}), "'head'"),
        "other model": (json.dumps(config | {"blocks": 2}), "'blocks'"),
        "other seed": (json.dumps(config | {"seed": 1}), "'seed'"),
        "one phase only": (json.dumps(config | {"phase": "head"}), "'phase'"),
        "fewer epochs": (json.dumps(config | {"epochs_head": 1}), "'epochs_head'"),
        "no class names": (json.dumps(config | {"model": {**config["model"], "class_names": None}}),
                           "'model.class_names'"),
    }
    for name, (edited, message) in edits.items():  # in this process: the refusal comes before any training
        path.write_text(edited)
        before = _tree(out)
        _refused_in_process(capfd, ["--out", out, "--resume"], message)
        assert _tree(out) == before, name
    path.write_text(text)


def test_resume_with_a_dataset_of_other_classes_is_refused_naming_both_lists(data, tmp_path, cli, killed_copy):
    out = killed_copy(tmp_path / "run", IN_FINETUNE_1)
    other = tmp_path / "other"
    shutil.copytree(data, other)
    names = (data / "class_names.txt").read_text().split()
    renamed = names[:-1] + ["goose"]  # as many classes, one of another name: the checkpoint shapes still fit
    (other / "class_names.txt").write_text("\n".join(renamed) + "\n")
    before = _tree(out)
    line = _refused(cli("--out", out, "--resume", "--data", other), str(other))
    assert str(renamed) in line and str(names) in line
    assert _tree(out) == before


# ---- storage errors during a run --------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """Mounts a tmpfs of the given size (MB) under tmp_path; skips where this machine does not allow it."""
    mounted = []

    def mount(megabytes):
        where = tmp_path / f"tmpfs{len(mounted)}"
        where.mkdir()
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={megabytes}m", "tmpfs", str(where)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.skip(f"cannot mount a {megabytes} MB tmpfs here (needs root): {proc.stderr.strip()}")
        mounted.append(where)
        return where

    yield mount
    for where in mounted:
        subprocess.run(["umount", "-l", str(where)], check=False)


def test_a_full_disk_is_one_line(data, small_disk, cli):
    out = small_disk(3) / "run"  # the first checkpoint (~9 MB) cannot fit
    proc = cli("--data", data, "--out", out, *TINY)
    assert "Event loop is closed" not in proc.stderr and "ERROR:absl" not in proc.stderr, proc.stderr[-3000:]
    _refused(subprocess.CompletedProcess(proc.args, proc.returncode, proc.stdout,
                                         _without_training_lines(proc.stderr)), str(out / "checkpoints"))


def _without_training_lines(stderr):
    """A run that fails mid-way has printed its --init random warning and an epoch line per finished epoch before
    the error; drop exactly those, so the rest must be the one error line."""
    return "\n".join(line for line in stderr.splitlines()
                     if not line.startswith(("train.run: warning: --init random", "head ", "finetune ")))


def test_a_disk_that_fills_up_keeps_the_previous_checkpoint(data, small_disk, cli, tmp_path, reference):
    out = small_disk(13) / "run"  # head/1 (~9 MB) fits, head/2 does not
    proc = cli("--data", data, "--out", out, *TINY)
    assert "Event loop is closed" not in proc.stderr and "ERROR:absl" not in proc.stderr, proc.stderr[-3000:]
    _refused(subprocess.CompletedProcess(proc.args, proc.returncode, proc.stdout,
                                         _without_training_lines(proc.stderr)), "No space left on device")
    assert _kept(out, "head") == [1]
    # the state left behind is a clean resume point: moved to a disk with room, it finishes like an uninterrupted run
    roomy = tmp_path / "roomy"
    shutil.copytree(out, roomy)
    _recovered(cli("--out", roomy, "--resume"))
    _same_as(roomy, reference)


# ---- data with nothing to learn ---------------------------------------------------------------------------


def test_every_label_ignored_is_refused_before_training(data, tmp_path, cli):
    blank = tmp_path / "blank"
    shutil.copytree(data, blank)
    for label in blank.rglob("SegmentationClass/*.npy"):
        np.save(label, np.full_like(np.load(label), -1))
    out = tmp_path / "run"
    proc = cli("--data", blank, "--out", out, *TINY)
    _refused(proc, "-1")
    assert "no labelled" in proc.stderr and not out.exists()
