"""The benchmark's tiny mode (what CI runs): both pipelines, valid JSON with the Table I columns."""

import json
import subprocess
import sys
from pathlib import Path

from nav import bench

ROOT = Path(__file__).resolve().parents[1]


def test_tiny_benchmark_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "nav.bench", "--depths", "1", "--resolutions", "64", "--reps", "1", "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(out.read_text())
    (row,) = report["rows"]
    assert (row["resolution"], row["output"], row["patches"]) == (64, 8, 64)
    assert row["vitjax"]["params"] == 2_151_168 + 384 * 200 + 200 + 200 * 100 + 100 + 100 * 7 + 7
    for fw in ("vitjax", "torch"):
        assert row[fw]["images_per_s"] > 0 and row[fw]["peak_rss_mb"] > 0
    assert row["ratio"] == row["vitjax"]["images_per_s"] / row["torch"]["images_per_s"]
    assert "ViT 1 block" in proc.stdout


def test_flop_count_matches_a_hand_count():
    # 901 tokens, one block: qkv 2*901*384*1152, attention 2*2*901^2*384, proj 2*901*384^2, mlp 2*2*901*384*1536
    block = 2 * 901 * 384 * 1152 + 4 * 901**2 * 384 + 2 * 901 * 384**2 + 4 * 901 * 384 * 1536
    head = 2 * 900 * (384 * 200 + 200 * 100 + 100 * 7)
    assert bench.model_flops(1, 240) == 2 * 900 * 192 * 384 + block + head


def test_bad_arguments(capsys):
    assert bench.main(["--resolutions", "100"]) == 2
    assert capsys.readouterr().err.count("\n") == 1
