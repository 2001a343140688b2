"""The benchmark's tiny mode (what CI runs): both pipelines, valid JSON with the Table I columns."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from nav.bench import cli as bench
from nav.bench import models as bench_models
from nav.bench import pipelines
from vitjax import controller
from vitjax.classes import CLASS_ID, CLASS_NAMES

ROOT = Path(__file__).resolve().parents[1]


def test_tiny_benchmark_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "nav.bench", "--depths", "1", "--resolutions", "64", "--reps", "2", "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(out.read_text())
    assert report["machine"]["cpus"] == os.cpu_count() and report["reps"] == 2
    assert report["command"] == " ".join(["python", *cmd[1:]]) and "commit" in report  # the run record
    (row,) = report["rows"]
    assert (row["resolution"], row["output"], row["patches"]) == (64, 8, 64)
    assert row["vitjax"]["params"] == 2_151_168 + 384 * 200 + 200 + 200 * 100 + 100 + 100 * 7 + 7
    for fw in ("vitjax", "torch"):
        assert row[fw]["images_per_s"] > 0 and row[fw]["peak_rss_mb"] > 0
    j, t = row["vitjax"], row["torch"]
    assert len(j["times_s"]) == len(t["times_s"]) == 2
    assert j["paired_ratios"] == [b / a for a, b in zip(j["times_s"], t["times_s"])]  # torch time / vitjax time
    assert row["ratio"] == j["ratio"] == float(np.median(j["paired_ratios"]))
    assert j["images_per_s"] == 1.0 / float(np.median(j["times_s"]))
    assert 0 < j["share_of_matmul"] < 1.5 and j["matmul_gflops"] > 0 and j["compile_s"] > 0 and t["warmup_s"] > 0
    assert "ViT 1 block" in proc.stdout


def test_ffi_and_auto_rows_time_the_kernel_and_the_measured_choice_beside_jax(tmp_path):
    """--ffi: a vitjax worker with the fused attention kernel, its build status in the row, paired too; --auto:
    one with what vitjax.fastest picks (timed in the worker), its choice in the row."""
    from vitjax import fastest
    from vitjax.kernels import attention_ffi

    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "nav.bench", "--depths", "1", "--resolutions", "64", "--reps", "1", "--ffi",
           "--auto", "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    (row,) = json.loads(out.read_text())["rows"]
    ffi = row["vitjax-ffi"]
    assert ffi["images_per_s"] > 0 and len(ffi["times_s"]) == 1 and row["vitjax"]["attention"] == "jax"
    assert ffi["attention"] == attention_ffi.status() and "ffi im/s" in proc.stdout
    auto = row["vitjax-auto"]
    assert auto["images_per_s"] > 0 and auto["auto"]["chosen_by"] in ("measured", "cached")
    assert set(auto["auto"]["ms"]) == set(fastest.candidates())  # a ViT row: the kernel too, where it builds and auto["auto"]["winner"] in auto["auto"]["ms"]
    assert auto["attention"] == (ffi["attention"] if fastest.CANDIDATES[auto["auto"]["winner"]][1] == "ffi" else "jax")
    assert "auto im/s" in proc.stdout


def test_flop_count_matches_a_hand_count():
    # 901 tokens, one block: qkv 2*901*384*1152, attention 2*2*901^2*384, proj 2*901*384^2, mlp 2*2*901*384*1536
    block = 2 * 901 * 384 * 1152 + 4 * 901**2 * 384 + 2 * 901 * 384**2 + 4 * 901 * 384 * 1536
    head = 2 * 900 * (384 * 200 + 200 * 100 + 100 * 7)
    assert bench_models.model_flops(1, 240) == 2 * 900 * 192 * 384 + block + head


def test_cnn_flop_count_matches_a_hand_count():
    # cnn24 at 64: conv1 7x7 3->64 on 32x32; layer1 (3 bottlenecks, width 64) on 16x16; layer2 (4, width 128),
    # its stride on the first 3x3 (16x16 -> 8x8) and on the projection.
    conv1 = 2 * 32 * 32 * 49 * 3 * 64
    l1 = 2 * 16 * 16 * (64 * 64 + 9 * 64 * 64 + 64 * 256 + 64 * 256)  # block 0, with its projection 64->256
    l1 += 2 * 2 * 16 * 16 * (256 * 64 + 9 * 64 * 64 + 64 * 256)
    l2 = 2 * (16 * 16 * 256 * 128 + 8 * 8 * (9 * 128 * 128 + 128 * 512 + 256 * 512))
    l2 += 3 * 2 * 8 * 8 * (512 * 128 + 9 * 128 * 128 + 128 * 512)
    head = 2 * 64 * (512 * 200 + 200 * 100 + 100 * 7)
    assert bench_models.model_flops("cnn24", 64) == conv1 + l1 + l2 + head
    # cnn32 adds layer3[0..1] (width 256, stride 2: 8x8 -> 4x4), the transposed 1x1 conv and the 3x3 refine
    l3 = 2 * (8 * 8 * 512 * 256 + 4 * 4 * (9 * 256 * 256 + 256 * 1024 + 512 * 1024))
    l3 += 2 * 4 * 4 * (1024 * 256 + 9 * 256 * 256 + 256 * 1024)
    up = 2 * 4 * 4 * 1024 * 512 + 2 * 8 * 8 * 9 * 512 * 512
    assert bench_models.model_flops("cnn32", 64) == conv1 + l1 + l2 + l3 + up + head


def test_tiny_cnn_benchmark_row(tmp_path):
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "nav.bench", "--depths", "1", "--cnns", "cnn24", "--resolutions", "64", "--reps",
           "1", "--no-torch", "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    vit_row, cnn_row = json.loads(out.read_text())["rows"]
    assert cnn_row["model"] == "CNN (24 layers)" and cnn_row["arch"] == "cnn24" and "depth" not in cnn_row
    assert cnn_row["vitjax"]["params"] == 1_444_928 + 512 * 200 + 200 + 200 * 100 + 100 + 100 * 7 + 7
    assert cnn_row["vitjax"]["images_per_s"] > 0 and vit_row["depth"] == 1


def test_bad_arguments(capsys):
    assert bench.main(["--resolutions", "100"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--resolutions must be a positive multiple of 8, got 100" in err
    assert bench.main(["--depths", "13"]) == 2
    assert capsys.readouterr().err == "bench: error: --depths must be 1..12, got 13\n"
    assert bench.main(["--cnns", "cnn32", "--resolutions", "120"]) == 2
    assert capsys.readouterr().err == "bench: error: --resolutions (with cnn32) must be a positive multiple of 16, got 120\n"


def test_a_failing_worker_is_reported_and_the_others_still_run():
    out = pipelines.measure_row(1, 64, 1, ["vitjax", "no-such-framework"])
    said = f"bench worker: unknown framework 'no-such-framework', expected one of {pipelines.FRAMEWORKS}"
    assert out["no-such-framework"] == {"error": f"exit 2: {said[:200]}"}  # the worker's last line, cut at 200
    assert len(out["vitjax"]["times_s"]) == 1 and "ratio" not in out["vitjax"]


def _class_maps(gh, gw):
    """Hand-made (gh, gw) maps for the controller comparison: nothing, a few cells of each line (one straddling
    the region-of-interest boundary, so partial coverage counts), both signs, saturation both ways, ignored
    patches, and random maps."""
    y, w = CLASS_ID["yellow-lane"], CLASS_ID["white-lane"]
    empty = np.zeros((gh, gw), np.int32)
    few_yellow, few_white = empty.copy(), empty.copy()
    boundary = int(5 / 8 * gh)  # the row the region of interest starts in (in part when 5/8 * gh is fractional)
    few_yellow[boundary, 0], few_yellow[-1, 1] = y, y
    few_white[boundary, -1], few_white[-2, -1] = w, w
    full_white, full_yellow = np.full((gh, gw), w, np.int32), np.full((gh, gw), y, np.int32)
    ignored_left = np.where(np.arange(gw) < gw // 2, -1, w).astype(np.int32)[None].repeat(gh, 0)
    ignored_right = ignored_left[:, ::-1].copy()  # white on the left only: saturates right for obstacles
    rng = np.random.default_rng(gh * 100 + gw)
    random = [rng.integers(-1, len(CLASS_NAMES), (gh, gw)).astype(np.int32) for _ in range(3)]
    return [empty, few_yellow, few_white, full_white, full_yellow, ignored_left, ignored_right, *random]


@pytest.mark.parametrize("task", ["lane", "obstacles"])
@pytest.mark.parametrize("grid", [(8, 8), (30, 30), (25, 25), (6, 10)])
def test_the_torch_pipelines_numpy_controller_is_vitjax_steer(task, grid):
    """nav.bench's PyTorch pipeline steers with numpy; it must give vitjax.controller.steer's omega."""
    config = controller.ControllerConfig(task=task)
    control = pipelines.numpy_controller(*grid, config)
    omegas = []
    for class_map in _class_maps(*grid):
        _, out = controller.steer(jnp.asarray(class_map), jnp.float32(0.0), config)
        omegas.append(control(class_map))
        assert omegas[-1] == pytest.approx(float(out["omega"]), abs=1e-5), class_map
    # The maps exercise both signs (lines on the right turn left, +omega) and saturation at +-omega_max.
    assert omegas[0] == 0.0
    assert min(omegas) == -config.omega_max and max(omegas) == config.omega_max
    if task == "lane":
        assert -config.omega_max < omegas[1] < 0 < omegas[2] < config.omega_max


def test_numpy_controller_refuses_the_integrating_form():
    with pytest.raises(ValueError, match="proportional"):
        pipelines.numpy_controller(8, 8, controller.ControllerConfig(form="integrating"))


def test_both_pipelines_use_the_project_constants():
    """The PyTorch head is the authors' nn.Sequential over vitjax's head widths (Linear at vitjax's layer
    names), and the benchmark's controller is the deployed lane controller."""
    import torch

    from convert.torch_reference import mlp_head

    for model, dim in ((1, 384), ("cnn24", 512)):
        config = bench_models.head_config(model)
        head = mlp_head(config.widths)
        linear = [(name, m) for name, m in head.named_children() if isinstance(m, torch.nn.Linear)]
        assert [name for name, _ in linear] == list(config.layer_names)
        assert [(m.in_features, m.out_features) for _, m in linear] == list(zip(config.widths, config.widths[1:]))
        assert config.widths == (dim, 200, 100, len(CLASS_NAMES))
    assert pipelines.CONTROL == controller.ControllerConfig(task="lane")
