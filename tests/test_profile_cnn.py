"""nav/bench/profile_cnn.py: the cut's convolutions read off the module (exact counts by kind), their FLOPs, a tiny
timed run with its JSON and the README block rendered from it (results/profiles.py), and refusals."""

import json

import pytest

from cli import run_record
from nav.bench import profile_cnn
from results import profiles


def _kinds(convs):
    out = {}
    for conv in convs:
        out[profile_cnn.kind(conv)] = out.get(profile_cnn.kind(conv), 0) + conv["count"]
    return out


def test_convolutions_of_the_cuts_by_kind():
    # cnn24: stem; layer1 3 x (1x1, 3x3, 1x1) + its projection; layer2 the same x 4, its first 3x3 and the
    # projection strided (24 in all). cnn32 adds layer3's first two blocks (4 1x1, a 3x3, and one more of each
    # strided) and the 3x3 refine: 32.
    cnn24 = profile_cnn.conv_shapes("cnn24", 64)
    assert _kinds(cnn24) == {"stem/2": 1, "1x1": 15, "3x3": 6, "3x3/2": 1, "1x1/2": 1}
    assert _kinds(profile_cnn.conv_shapes("cnn32", 64)) == {"stem/2": 1, "1x1": 19, "3x3": 8, "3x3/2": 2, "1x1/2": 2}
    stem = cnn24[0]
    assert (stem["kernel"], stem["stride"], stem["padding"], stem["input"], stem["cout"]) == (7, 2, 3, [64, 64, 3], 64)
    assert profile_cnn.gflop(stem) == pytest.approx(2 * 32 * 32 * 49 * 3 * 64 / 1e9)
    expand = [c for c in cnn24 if (c["kernel"], c["input"], c["cout"]) == (1, [8, 8, 128], 512)]
    assert [c["count"] for c in expand] == [4]  # layer2's conv3 in each of its 4 blocks, at stride 8


def test_timed_run_and_json(tmp_path, capsys):
    argv = ["--cnns", "cnn24", "--resolutions", "32", "--reps", "1", "--rounds", "2", "--json", str(tmp_path / "profile_cnn.json")]
    assert profile_cnn.main(argv) == 0
    rec = json.loads((tmp_path / "profile_cnn.json").read_text())
    assert rec["command"] == "python -m nav.bench.profile_cnn " + " ".join(argv)
    assert all(k in rec for k in run_record.RECORD_KEYS)
    (row,) = rec["rows"]
    assert (row["arch"], row["resolution"]) == ("cnn24", 32)
    assert sum(g["count"] for g in row["kinds"].values()) == 24
    for impl in ("vitjax", "torch"):
        total = sum(g[f"{impl}_ms"] for g in row["kinds"].values())
        assert row["conv_ms"][impl] == pytest.approx(total)
        assert row["rest_ms"][impl] == pytest.approx(row["backbone_ms"][impl] - total)
    g = row["kinds"]["1x1"]
    assert g["xla_conv_gflops"] == pytest.approx(g["gflop"] / (g["xla_conv_ms"] / 1e3))
    assert row["backbone_ratio"] == pytest.approx(row["backbone_ms"]["torch"] / row["backbone_ms"]["vitjax"])
    assert "backbone: vitjax" in capsys.readouterr().out
    table = profiles.profile_cnn(tmp_path)  # the README's block, rendered from this file
    b, rest = row["backbone_ms"], row["rest_ms"]
    assert (f"| cnn24 | 32 | 1x1 | 15 | {g['gflop']:.2f} | {g['vitjax_ms']:.1f} | {g['xla_conv_ms']:.1f} | "
            f"{g['torch_ms']:.1f} | {g['vitjax_gflops']:.0f} | {g['xla_conv_gflops']:.0f} | {g['torch_gflops']:.0f} |") in table
    assert (f"| cnn24 | 32 | {b['vitjax']:.1f} ({rest['vitjax']:.1f}) | {b['torch']:.1f} ({rest['torch']:.1f}) | "
            f"{row['backbone_ratio']:.2f} |") in table
    assert "`results/profile_cnn.json` (commit" in table


@pytest.mark.parametrize("argv, message", [
    (["--cnns", "cnn50"], "--cnns: unknown cut 'cnn50', not one of ('cnn24', 'cnn32')"),
    (["--cnns", "cnn32", "--resolutions", "40"], "--resolutions: cnn32 needs a multiple of 16, got 40"),
    (["--rounds", "0"], "--rounds must be >= 1, got 0"),
])
def test_refusals(argv, message, capsys):
    assert profile_cnn.main(argv) == 2
    err = capsys.readouterr().err
    assert err == f"profile_cnn: error: {message}\n"
