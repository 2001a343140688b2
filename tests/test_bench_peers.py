"""The benchmark's deployment peers (nav/bench/peers.py): each runs the reference network exactly, and the tiny
benchmark with --peers times them beside vitjax with paired ratios and their versions in the JSON."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nav.bench import pipelines
from nav.bench import models as bench_models
from nav.bench import peers as bench_peers

ROOT = Path(__file__).resolve().parents[1]
# Skipped with the reason where the `bench` extra is not installed (CI installs it: the README's test command).
needs_peers = pytest.mark.skipif(any(bench_peers.missing_package(p) for p in bench_peers.PEERS),
                                 reason="the bench extra (onnx, onnxruntime, openvino) is not installed")


def _reference_logp(x):
    import torch

    ref = bench_peers.deployed_model(1, 64, argmax=False)
    with torch.no_grad():
        return ref(torch.from_numpy(x)).numpy()  # (64, C)


def test_the_deployed_model_is_the_reference_pipelines_network():
    """Resizing the position embedding once gives the eager reference's outputs: the same seed, the same
    weights, the same log-probabilities as VisionTransformer.forward + the head at 64x64 and 240x240."""
    import torch

    from convert.torch_reference import VisionTransformer, mlp_head

    for r in (64, 240):
        torch.manual_seed(0)  # nav.bench.pipelines.pipeline_torch's construction order
        backbone, head = VisionTransformer(depth=1).eval(), mlp_head(bench_models.head_config(1).widths).eval()
        with torch.no_grad():  # pos_embed is zero at init: give the bicubic resize something to do
            backbone.pos_embed.normal_(generator=torch.Generator().manual_seed(1))
        model = bench_peers.deployed_model(1, r, argmax=False)
        x = torch.randn(1, 3, r, r, generator=torch.Generator().manual_seed(2))
        with torch.no_grad():
            model.backbone.load_state_dict(backbone.state_dict())
            model.pos.copy_(backbone.interpolate_pos_encoding((r // 8) ** 2, r, r))
            want = head(backbone(x)[0][0, 1:])
            got = model(x)
        assert torch.equal(got, want)
        assert bench_peers.deployed_model(1, r)(x).shape == ((r // 8) ** 2,)


@needs_peers
@pytest.mark.parametrize("peer,atol", [("torch-compile", 1e-5), ("onnxruntime", 1e-5), ("openvino-f32", 1e-5),
                                       ("openvino", 0.05)])
def test_each_peer_runs_the_reference_network(peer, atol):
    """f32 peers agree with eager PyTorch to float rounding; OpenVINO's default precision (bf16 on AMX) to
    bf16 rounding, and its reported precision says which it chose."""
    x = np.random.default_rng(0).standard_normal((1, 3, 64, 64)).astype(np.float32)
    want = _reference_logp(x)
    run, info = bench_peers.runner(peer, 1, 64, threads=2, argmax=False)
    got = np.asarray(run(x))
    assert got.shape == want.shape
    assert np.abs(got - want).max() <= atol
    if peer != "torch-compile":  # the exported graph ends in ArgMax (torch.compile's argmax is torch's own)
        labels_run, _ = bench_peers.runner(peer, 1, 64, threads=2)
        labels = np.asarray(labels_run(x))
        assert labels.shape == (64,) and np.mean(labels == want.argmax(-1)) >= (1.0 if atol < 1e-3 else 0.9)
    if peer == "openvino-f32":
        assert info["openvino_precision"] == "f32"
    if peer.startswith("openvino"):
        assert info["openvino"].startswith("2026.4.1") and info["onnx_opset"] == 17


@needs_peers
def test_tiny_benchmark_with_peers_writes_ratios_and_versions(tmp_path):
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "nav.bench", "--depths", "1", "--resolutions", "64", "--reps", "2", "--bf16",
           "--peers", "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    (row,) = json.loads(out.read_text())["rows"]
    others = ("torch", *bench_peers.PEERS)
    for fw in others:
        assert row[fw]["images_per_s"] > 0 and len(row[fw]["times_s"]) == 2, (fw, row[fw])
    assert row["torch-compile"]["torch"] == row["torch"]["torch"] and row["torch-compile"]["compile_s"] > 0
    assert row["onnxruntime"]["onnxruntime"] == "1.32.0"
    assert row["openvino-f32"]["openvino_precision"] == "f32"
    for fw in ("vitjax", "vitjax-bf16"):  # the vitjax pipelines the command asked for (no --ffi)
        j = row[fw]
        assert set(j["ratios"]) == set(others)
        assert set(j["peer_rounds"]["ratios"]) == set(bench_peers.PEERS)  # the peers' own paired rounds
        for other in others:
            mine = j["times_s"] if other == "torch" else j["peer_rounds"]["times_s"]
            paired = [b / a for a, b in zip(mine, row[other]["times_s"])]  # other's time / vitjax's
            assert j["ratios"][other]["paired"] == paired
            assert j["ratios"][other]["median"] == float(np.median(paired))
        assert j["ratio"] == j["ratios"]["torch"]["median"]
    b = row["vitjax-bf16"]
    assert b["matmul_bf16_gflops"] > 0 and 0 < b["share_of_bf16_matmul"] < b["share_of_matmul"] * 20
    assert "share_of_bf16_matmul" not in row["vitjax"]
    assert "  openvino-f32" in proc.stdout and "vitjax-bf16/openvino" in proc.stdout


def test_a_peer_without_its_package_is_one_line(monkeypatch, capsys):
    monkeypatch.setitem(bench_peers.PEER_PACKAGES, "onnxruntime", ("no_such_package_vitjax",))
    assert pipelines.serve("onnxruntime", 1, 64) == 2
    assert capsys.readouterr().err == ("bench worker: onnxruntime needs the package 'no_such_package_vitjax': "
                                       "pip install -e '.[bench]'\n")


@pytest.mark.parametrize("arch", ["cnn24", "cnn32"])
def test_the_deployed_cnn_is_the_eager_pipelines_network(arch):
    """The exported CNN network gives the eager row's log-probabilities (same seed, same modules), and its
    patch order is the ViT's: row-major over the (R/8, R/8) grid."""
    import torch

    x = torch.randn(1, 3, 64, 64, generator=torch.Generator().manual_seed(2))
    backbone, head = bench_models.torch_network(arch)
    with torch.no_grad():
        want = head(bench_models.torch_patch_features(arch, backbone, x))  # what the eager row computes
        got = bench_peers.deployed_model(arch, 64, argmax=False)(x)
        grid = head(backbone(x)[0].permute(1, 2, 0))  # (8, 8, C): cell (i, j) of the stride-8 map
    assert torch.equal(got, want)
    torch.testing.assert_close(got.reshape(8, 8, -1), grid, rtol=1e-5, atol=1e-5)


@needs_peers
def test_onnxruntime_runs_the_cnn_network():
    import torch

    x = np.random.default_rng(0).standard_normal((1, 3, 64, 64)).astype(np.float32)
    with torch.no_grad():
        want = bench_peers.deployed_model("cnn24", 64, argmax=False)(torch.from_numpy(x)).numpy()
    run, _ = bench_peers.runner("onnxruntime", "cnn24", 64, threads=2, argmax=False)
    assert np.abs(np.asarray(run(x)) - want).max() <= 1e-4
