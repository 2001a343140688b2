"""nav/bench/profile_step.py: the parts of one nav.step, their shares and matmul rates, at a tiny size; refusals."""

import json

import numpy as np
import pytest

from nav.bench import profile_step
from cli import run_record


def test_parts_shares_and_json(tmp_path, capsys):
    argv = ["--depths", "1", "--resolutions", "32", "--reps", "2", "--rounds", "3", "--attention-chunk", "8", "--json",
            str(tmp_path / "p.json")]
    assert profile_step.main(argv) == 0
    rec = json.loads((tmp_path / "p.json").read_text())
    assert rec["command"] == "python -m nav.bench.profile_step " + " ".join(argv)
    assert all(k in rec for k in run_record.RECORD_KEYS)
    (row,) = rec["rows"]
    assert (row["depth"], row["resolution"], row["tokens"], row["attention_chunk"]) == (1, 32, 17, 8)
    assert set(row["parts_s"]) == set(profile_step.PARTS) and all(t >= 0 for t in row["parts_s"].values())
    for part, t in row["parts_s"].items():
        assert row["shares"][part] == pytest.approx(t / row["step_s"])
    mm = sum(row["parts_s"][p] for p in profile_step.MATMUL_PARTS)
    assert row["matmul_share"] == pytest.approx(mm / row["step_s"])
    assert row["square_matmul_gflops"] > 0 and row["compute_dtype"] == "float32"
    assert all(len(v) == 3 for v in row["round_s"].values()) and row["step_s"] == np.median(row["round_s"]["step"])
    assert row["parts_s"]["dense"] == np.median(row["round_s"]["dense"])
    assert "vit1" in capsys.readouterr().out


def test_ffi_row_gives_the_kernel_whole_and_its_rate_beside_the_dense_matmuls(tmp_path):
    from vitjax.kernels import attention_ffi

    argv = ["--depths", "1", "--resolutions", "32", "--reps", "2", "--rounds", "2", "--ffi", "--json",
            str(tmp_path / "p.json")]
    assert profile_step.main(argv) == 0
    (row,) = json.loads((tmp_path / "p.json").read_text())["rows"]
    att = row["attention"]
    assert att["impl"] == "ffi" and att["status"] == attention_ffi.status()
    assert row["parts_s"]["softmax"] == 0 and row["parts_s"]["attention_mm"] == att["s"]  # one call does both
    assert att["gflops"] == pytest.approx(4 * 17**2 * 384 / att["s"] / 1e9) and att["share"] == pytest.approx(
        att["s"] / row["step_s"])
    assert row["dense_gflops"] == pytest.approx(2 * 17 * (4 * 384**2 + 2 * 384 * 1536) / row["parts_s"]["dense"] / 1e9)


def test_attention_matmuls_are_the_attention_without_softmax():
    import jax
    import numpy as np

    from vitjax import attention

    q, k, v = (jax.random.normal(jax.random.key(i), (1, 2, 20, 4)) for i in range(3))
    blocks = np.asarray(profile_step.attention_matmuls(q, k, v, 8, None))  # 3 blocks of 7 rows (one padded)
    n_blocks, size = attention.balanced_blocks(20, 8)
    want = np.asarray(jax.numpy.einsum("bhqk,bhkd->bhqd", jax.numpy.einsum("bhqd,bhkd->bhqk", q, k), v))
    got = np.asarray(attention._from_blocks(blocks, 20))
    assert (n_blocks, size) == (3, 7)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("argv, message", [
    (["--resolutions", "30"], "--resolutions must be a positive multiple of 8, got 30"),
    (["--depths", "13"], "--depths: a ViT depth must be 1..12, got 13"),
    (["--reps", "0"], "--reps must be >= 1, got 0"),
    (["--rounds", "0"], "--rounds must be >= 1, got 0"),
    (["--json", "/nonexistent/dir/p.json"], "--json /nonexistent/dir/p.json: no such directory"),
])
def test_bad_input_is_one_line(argv, message, capsys):
    assert profile_step.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
