"""convert.flax_to_onnx and the ONNX runtimes of nav.run: the exported graph against the model itself (log-probs
and classes), the overwrite rule, and the same commands as the JAX pipeline on recorded frames."""

import dataclasses
import hashlib
import json

import cv2
import jax
import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("openvino")
pytest.importorskip("torch")

import vitjax  # noqa: E402
from convert import flax_to_onnx, onnx_export, onnx_format  # noqa: E402
from nav import run as nav_run  # noqa: E402
from nav.robot.onnx_policy import onnx_policy  # noqa: E402
from nav.robot.policy import vit_policy  # noqa: E402
from vitjax import backbones, heads, resnet, segmenter, vit  # noqa: E402
from vitjax.classes import CLASS_NAMES  # noqa: E402

R = 64


def _save(out, backbone_cfg):
    """A random segmenter with the controller's classes, saved as train.run's model/ directory."""
    cfg = segmenter.SegmenterConfig(backbone_cfg, heads.HeadConfig("mlp", len(CLASS_NAMES),
                                                                   dim=backbones.feature_dim(backbone_cfg)))
    segmenter.save(out, segmenter.init(jax.random.key(0), cfg), cfg, CLASS_NAMES, R, {"test": "random"})
    return out


@pytest.fixture(scope="module")
def vit_run(tmp_path_factory):
    return _save(tmp_path_factory.mktemp("vit") / "model", vit.ViTConfig(depth=1))


@pytest.fixture(scope="module")
def exported(vit_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx") / "model.onnx"
    assert flax_to_onnx.main(["--run", str(vit_run), "--out", str(out)]) == 0
    return out


def frames(n=3, shape=(48, 64, 3)):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(n)]


def test_the_export_matches_the_model_and_carries_its_metadata(vit_run, exported, capsys):
    model = vitjax.load(vit_run)
    images = np.stack([cv2.resize(f, (R, R)) for f in frames(4)])
    found = onnx_export.parity(model, exported, images)
    assert found["max_abs_log_prob_diff"] <= 1e-4 and found["same_class"] >= 0.999
    assert found["patches"] == 4 * (R // 8) ** 2
    meta = onnx_format.read_metadata(exported)
    assert meta == {"resolution": R, "class_names": list(CLASS_NAMES), "backbone": "vit-1"}


def test_a_resnet_cut_exports_too(tmp_path, capsys):
    run = _save(tmp_path / "cnn" / "model", resnet.ResNetConfig("cnn24"))
    out = tmp_path / "cnn.onnx"
    assert flax_to_onnx.main(["--run", str(run), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert said.startswith(f"wrote {out}: cnn24 at 64x64, 7 classes") and "of 512 patches the same class" in said
    found = onnx_export.parity(vitjax.load(run), out, np.stack([cv2.resize(f, (R, R)) for f in frames(2)]))
    assert found["max_abs_log_prob_diff"] <= 1e-4


def test_an_existing_file_is_replaced_only_when_ours_and_asked(exported, tmp_path, vit_run, capsys):
    foreign = tmp_path / "other.onnx"
    foreign.write_bytes(b"not ours")
    assert flax_to_onnx.main(["--run", str(vit_run), "--out", str(foreign), "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not an ONNX file that python -m convert.flax_to_onnx wrote" in err
    assert foreign.read_bytes() == b"not ours"
    before = hashlib.sha256(exported.read_bytes()).hexdigest()
    assert flax_to_onnx.main(["--run", str(vit_run), "--out", str(exported)]) == 2
    assert "already exists; pass --overwrite" in capsys.readouterr().err
    assert hashlib.sha256(exported.read_bytes()).hexdigest() == before


def test_a_graph_that_disagrees_is_never_renamed_into_place(vit_run, tmp_path):
    out = tmp_path / "model.onnx"

    def disagree(path):
        raise flax_to_onnx.ExportMismatch("differs")

    with pytest.raises(flax_to_onnx.ExportMismatch):
        onnx_export.write(vitjax.load(vit_run), R, out, verify=disagree)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino-f32"])
def test_the_runtimes_steer_as_the_jax_pipeline(vit_run, exported, runtime):
    """Same resize, normalisation and controller around the graph: the commands of nav.step, frame by frame."""
    ours = vit_policy(vitjax.load(vit_run), task="lane", resolution=R)
    theirs = onnx_policy(exported, runtime, task="lane")
    for f in frames(3):
        v, omega, out = ours(f)
        v2, omega2, out2 = theirs(f)
        assert np.array_equal(np.asarray(out["class_map"]), out2["class_map"])
        assert (v2, omega2) == pytest.approx((v, omega), abs=1e-5)


def test_nav_run_drives_a_recorded_folder_on_onnxruntime(exported, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(frames()):
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    log = tmp_path / "commands.jsonl"
    code = nav_run.main(["--run", str(exported), "--runtime", "onnxruntime", "--source", str(folder), "--rate", "50",
                         "--commands", str(log)])
    assert code == 0
    commands = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(commands) == 4 and (commands[-1]["v"], commands[-1]["omega"]) == (0.0, 0.0)


@pytest.mark.parametrize("args, message", [
    (lambda run, onnx: ["--run", str(run), "--runtime", "onnxruntime"], "runs an .onnx file, and"),
    (lambda run, onnx: ["--run", str(onnx), "--runtime", "openvino", "--resolution", "128"],
     f"was exported for {R}x{R}, not --resolution 128"),
    (lambda run, onnx: ["--run", str(onnx), "--runtime", "openvino", "--compute-dtype", "float32"],
     "--compute-dtype applies to --runtime jax"),
    (lambda run, onnx: ["--run", str(onnx), "--runtime", "onnxruntime", "--attention", "ffi"],
     "--attention applies to --runtime jax"),
    (lambda run, onnx: ["--run", str(run / "model.json"), "--runtime", "onnxruntime"], "is not an ONNX file"),
])
def test_nav_run_refuses_what_an_onnx_runtime_cannot_drive(vit_run, exported, tmp_path, capsys, args, message):
    code = nav_run.main([*args(vit_run, exported), "--source", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and err.startswith("nav.run: error: ") and message in err


def test_an_export_of_other_classes_is_refused_by_the_policy(tmp_path, vit_run):
    other = tmp_path / "other.onnx"
    model = dataclasses.replace(vitjax.load(vit_run), class_names=tuple(f"c{i}" for i in range(7)))
    onnx_export.write(model, R, other)
    with pytest.raises(onnx_format.OnnxModelError, match="not the controller's classes"):
        onnx_policy(other, "onnxruntime", task="lane")
