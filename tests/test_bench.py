"""The benchmark's tiny mode (what CI runs): both pipelines, valid JSON with the Table I columns."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from nav import bench

ROOT = Path(__file__).resolve().parents[1]


def test_tiny_benchmark_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "nav.bench", "--depths", "1", "--resolutions", "64", "--reps", "2", "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(out.read_text())
    assert report["machine"]["cpus"] == os.cpu_count() and report["reps"] == 2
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


def test_flop_count_matches_a_hand_count():
    # 901 tokens, one block: qkv 2*901*384*1152, attention 2*2*901^2*384, proj 2*901*384^2, mlp 2*2*901*384*1536
    block = 2 * 901 * 384 * 1152 + 4 * 901**2 * 384 + 2 * 901 * 384**2 + 4 * 901 * 384 * 1536
    head = 2 * 900 * (384 * 200 + 200 * 100 + 100 * 7)
    assert bench.model_flops(1, 240) == 2 * 900 * 192 * 384 + block + head


def test_bad_arguments(capsys):
    assert bench.main(["--resolutions", "100"]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_a_failing_worker_is_reported_and_the_others_still_run():
    out = bench.measure_row(1, 64, 1, ["vitjax", "no-such-framework"])
    assert out["no-such-framework"] == {
        "error": "exit 2: bench worker: unknown framework 'no-such-framework', expected one of "
                 "('vitjax', 'vitjax-bf16', 'torch')"}
    assert len(out["vitjax"]["times_s"]) == 1 and "ratio" not in out["vitjax"]
