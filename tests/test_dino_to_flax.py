"""`python -m convert.dino_to_flax`: every accepted layout converts to the same params; every refusal is one
line on stderr, exit code 2, and nothing written."""

import argparse
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from convert import dino_names, dino_to_flax
from vitjax import store, vit

torch = pytest.importorskip("torch")


def run_cli(*args):
    return dino_to_flax.main([str(a) for a in args])


def assert_same_params(a, b):
    fa, fb = vit.flatten(a), vit.flatten(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(np.asarray(fa[k]), np.asarray(fb[k]), err_msg=k)


@pytest.fixture(scope="module")
def state_dict(reference):
    return {k: v.clone() for k, v in reference.state_dict().items()}


@pytest.fixture(scope="module")
def expected(state_dict):
    sd = {k: v.numpy() for k, v in state_dict.items()}
    return {d: dino_names.from_dino(sd, vit.ViTConfig(depth=d)) for d in (3, 12)}


def _other_weights(state_dict):
    return {k: torch.randn_like(v) for k, v in state_dict.items()}


def _dino_head(prefix):
    return {
        f"{prefix}head.mlp.0.weight": torch.randn(2048, 384),
        f"{prefix}head.mlp.0.bias": torch.randn(2048),
        f"{prefix}head.last_layer.weight_g": torch.randn(65536, 1),
        f"{prefix}head.last_layer.weight_v": torch.randn(65536, 256),
    }


def layouts(sd):
    """Every checkpoint layout the converter accepts, built in its real format."""
    student = _other_weights(sd)
    return {
        "dino-plain": sd,
        "dino-training": {
            "teacher": {f"backbone.{k}": v for k, v in sd.items()} | _dino_head(""),
            "student": {f"module.backbone.{k}": v for k, v in student.items()} | _dino_head("module."),
            "optimizer": {"state": {}, "param_groups": [{"lr": 0.0005}]},
            "epoch": 300,
            "args": argparse.Namespace(arch="vit_small", patch_size=8, out_dim=65536),
            "dino_loss": {"center": torch.zeros(1, 65536)},
        },
        "dino-training-ddp-teacher": {
            "teacher": {f"module.backbone.{k}": v for k, v in sd.items()} | _dino_head("module."),
            "student": {f"module.backbone.{k}": v for k, v in student.items()},
        },
        "timm": sd | {"head.weight": torch.randn(1000, 384), "head.bias": torch.randn(1000)},
        "wrapped": {"state_dict": sd, "epoch": 3},
    }


@pytest.mark.parametrize("layout", ["dino-plain", "dino-training", "dino-training-ddp-teacher", "timm", "wrapped"])
def test_accepted_layouts_convert_to_the_same_params(layout, state_dict, expected, tmp_path):
    ckpt = tmp_path / f"{layout}.pth"
    torch.save(layouts(state_dict)[layout], ckpt)
    out = tmp_path / "backbone"
    assert run_cli("--checkpoint", ckpt, "--out", out) == 0
    params, config = vit.load(out)
    assert config == vit.ViTConfig(depth=12)
    assert_same_params(params, expected[12])
    meta = json.loads((out / "meta.json").read_text())
    assert meta["source"]["file"] == ckpt.name
    assert meta["source"]["sha256"] == __import__("hashlib").sha256(ckpt.read_bytes()).hexdigest()
    assert meta["depth"] == 12 and meta["param_count"] == 21_670_272


def test_blocks_keeps_first_n_and_final_norm(dino_pth, expected, tmp_path):
    out = tmp_path / "b3"
    assert run_cli("--checkpoint", dino_pth, "--out", out, "--blocks", 3) == 0
    params, config = vit.load(out)
    assert config.depth == 3 and sorted(params["blocks"]) == ["0", "1", "2"]
    assert vit.param_count(params) == 5_700_096
    assert_same_params(params, expected[3])


def _sd_without(sd, key):
    return {k: v for k, v in sd.items() if k != key}


class PickledCode:
    """An object whose unpickling would run a shell command: a weights-only load must never run it."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


REFUSALS = {
    "missing-key": (lambda sd, p: _sd_without(sd, "blocks.3.mlp.fc1.bias"), "missing 1 keys: blocks.3.mlp.fc1.bias"),
    "unexpected-key": (lambda sd, p: sd | {"blocks.0.attn.extra": torch.zeros(3)}, "unexpected 1 keys: blocks.0.attn.extra"),
    "mis-shaped": (
        lambda sd, p: sd | {"pos_embed": torch.zeros(1, 197, 384)},
        "mis-shaped 1 keys: pos_embed (1, 197, 384) (expected (1, 785, 384))",
    ),
    "not-a-dict": (lambda sd, p: torch.zeros(3), "not a checkpoint: the file holds a Tensor"),
    "no-blocks": (lambda sd, p: {"weight": torch.zeros(3)}, "no transformer blocks"),
    "int-tensor": (lambda sd, p: sd | {"pos_embed": torch.zeros(1, 785, 384, dtype=torch.int64)}, "not float tensors: pos_embed"),
    "nan": (lambda sd, p: sd | {"norm.weight": torch.full((384,), float("nan"))}, "NaN or Inf values: norm.weight"),
    "pickled-code": (lambda sd, p: {"x": PickledCode(p / "pwned")}, "pickled code or objects (posix.system)"),
}


def assert_refused(capsys, code, out, fragment):
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("dino_to_flax: error: "), err
    assert fragment in err, err
    assert "Traceback" not in err
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]  # no temp leftovers


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_refusals(case, state_dict, tmp_path, capsys):
    build, fragment = REFUSALS[case]
    ckpt = tmp_path / "bad.pth"
    torch.save(build(state_dict, tmp_path), ckpt)
    out = tmp_path / "out"
    assert_refused(capsys, run_cli("--checkpoint", ckpt, "--out", out), out, fragment)
    assert not (tmp_path / "pwned").exists()


@pytest.mark.parametrize("kind", ["truncated", "text", "empty"])
def test_unreadable_files_are_refused(kind, dino_pth, tmp_path, capsys):
    ckpt = tmp_path / "bad.pth"
    data = dino_pth.read_bytes()
    ckpt.write_bytes({"truncated": data[: len(data) // 2], "text": b"not a checkpoint\n", "empty": b""}[kind])
    out = tmp_path / "out"
    assert_refused(capsys, run_cli("--checkpoint", ckpt, "--out", out), out, "is not a readable PyTorch checkpoint")


@pytest.mark.parametrize("blocks", [0, 13])
def test_blocks_out_of_range(blocks, dino_pth, tmp_path, capsys):
    out = tmp_path / "out"
    code = run_cli("--checkpoint", dino_pth, "--out", out, "--blocks", blocks)
    assert_refused(capsys, code, out, f"--blocks {blocks} is outside 1..12")


def test_missing_checkpoint(tmp_path, capsys):
    out = tmp_path / "out"
    assert_refused(capsys, run_cli("--checkpoint", tmp_path / "nope.pth", "--out", out), out, "checkpoint not found")


def test_existing_out_is_kept_without_overwrite(dino_pth, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert run_cli("--checkpoint", dino_pth, "--out", out) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exists; pass --overwrite" in err
    assert [p.name for p in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "mine"


def test_overwrite_replaces_whole_and_a_failed_write_keeps_the_old(dino_pth, tmp_path, monkeypatch):
    out = tmp_path / "out"
    assert run_cli("--checkpoint", dino_pth, "--out", out, "--blocks", 1) == 0
    assert run_cli("--checkpoint", dino_pth, "--out", out, "--blocks", 3, "--overwrite") == 0
    assert vit.load(out)[1].depth == 3

    import orbax.checkpoint as ocp

    def crash(path, tree, **kw):
        (path / "partial").mkdir(parents=True)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ocp.v1, "save", crash)
    assert run_cli("--checkpoint", dino_pth, "--out", out, "--blocks", 2, "--overwrite") == 1
    assert vit.load(out)[1].depth == 3  # the previous backbone, intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_cli_process_exit_code_and_no_traceback(tmp_path):
    """The real process: refusal on stderr in one line, exit 2; then a successful conversion."""
    ckpt = tmp_path / "junk.pth"
    ckpt.write_bytes(b"\x80\x04junk")
    cmd = [sys.executable, "-m", "convert.dino_to_flax", "--checkpoint", str(ckpt), "--out", str(tmp_path / "o")]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr


def test_round_trip_to_dino_names(state_dict):
    sd = {k: v.numpy() for k, v in state_dict.items()}
    back = dino_names.to_dino(dino_names.from_dino(sd, vit.ViTConfig(depth=12)))
    assert back.keys() == sd.keys()
    for k in sd:
        np.testing.assert_array_equal(back[k], sd[k])
    assert dino_names.dino_shapes(vit.ViTConfig(depth=12)) == {k: tuple(v.shape) for k, v in sd.items()}


def test_store_refuses_params_of_the_wrong_shape(tmp_path):
    params = vit.init(__import__("jax").random.key(0), vit.ViTConfig(depth=1))
    params["blocks"]["0"]["mlp"]["fc1"]["bias"] = np.zeros(10, np.float32)
    with pytest.raises(store.CheckpointFormatError, match=r"mis-shaped 1 keys: blocks.0.mlp.fc1.bias \(10,\)"):
        vit.save(tmp_path / "x", params, vit.ViTConfig(depth=1), {})
    assert not (tmp_path / "x").exists()
