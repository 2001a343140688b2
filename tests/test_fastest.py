"""`auto` by measurement (vitjax/fastest.py): a measured winner among the candidates this machine runs, cached
per machine, model and code, re-measured when the CPU or the code differs, a broken cache ignored.

Run from the repo root:  .venv/bin/python -m pytest -q tests/test_fastest.py
"""
from __future__ import annotations

import json

import jax
import pytest

from vitjax import fastest, heads, segmenter, vit
from vitjax.kernels import attention_ffi, build


@pytest.fixture()
def tiny():
    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig("linear", 7))
    key = jax.random.key(0)
    params = {"backbone": vit.init(key, cfg.backbone), "head": heads.init(jax.random.fold_in(key, 1), cfg.head)}
    return segmenter.Segmenter(params, cfg, tuple(range(7)), 64, {})


def test_measures_once_then_reuses_the_answer(tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("VITJAX_KERNEL_CACHE", str(tmp_path))
    first = fastest.choose(tiny, 64, rounds=2)
    expected = {"float32", "bfloat16"} | ({"float32+ffi", "bfloat16+ffi"} if attention_ffi.available() else set())
    assert set(first["ms"]) == expected and not first["cached"]
    assert first["winner"] == min(first["ms"], key=first["ms"].get)
    assert (first["compute_dtype"], first["attention"]) == fastest.CANDIDATES[first["winner"]]
    again = fastest.choose(tiny, 64)
    assert again["cached"] and again["winner"] == first["winner"] and again["ms"] == first["ms"]
    monkeypatch.setattr(build, "cpu_flags", lambda: "another cpu")
    assert not fastest.choose(tiny, 64, rounds=1)["cached"]  # another machine measures again
    monkeypatch.setattr(fastest, "code_digest", lambda: "another vitjax")
    assert not fastest.choose(tiny, 64, rounds=1)["cached"]  # so does changed code
    assert len(json.loads((tmp_path / "fastest.json").read_text())) == 3


def test_a_broken_cache_is_measured_over(tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("VITJAX_KERNEL_CACHE", str(tmp_path))
    (tmp_path / "fastest.json").write_text("{not json")
    choice = fastest.choose(tiny, 64, rounds=1)
    assert not choice["cached"] and choice["winner"] in fastest.CANDIDATES
    assert json.loads((tmp_path / "fastest.json").read_text())  # rewritten whole


def test_flags_that_name_one_candidate_time_nothing(tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("VITJAX_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setattr(fastest, "measure", lambda *a, **k: pytest.fail("nothing to measure"))
    f32 = fastest.resolve(tiny, 64, "float32", "jax")
    assert (f32["compute_dtype"], f32["attention"], f32["chosen_by"], f32["ms"]) == (None, "jax", "flags", {})
    bf16 = fastest.resolve(tiny, 64, "bfloat16", "ffi")  # named, it stays a candidate where the kernel cannot build
    assert (bf16["compute_dtype"], bf16["attention"], bf16["winner"]) == ("bfloat16", "ffi", "bfloat16+ffi")
    assert fastest.summary(f32) == "runs float32 (as the flags say)"
    assert not (tmp_path / "fastest.json").exists()


def test_auto_measures_among_what_the_fixed_flag_leaves(tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("VITJAX_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setattr(attention_ffi, "available", lambda: True)  # the pool, not the kernel, is under test
    seen = []
    monkeypatch.setattr(fastest, "measure", lambda m, r, rounds, among: seen.append(among) or
                        {name: 2.0 if name == "float32+ffi" else 3.0 for name in among})
    choice = fastest.resolve(tiny, None, "float32", "auto")
    assert seen == [["float32", "float32+ffi"]] and choice["winner"] == "float32+ffi"
    assert (choice["compute_dtype"], choice["attention"], choice["chosen_by"]) == (None, "ffi", "measured")
    assert fastest.summary(choice) == "runs float32+ffi, the fastest here (measured: float32+ffi 2.0 ms, float32 3.0 ms)"
    assert fastest.resolve(tiny, 64, "float32", "auto")["chosen_by"] == "cached" and len(seen) == 1
    fastest.resolve(tiny, 64, "auto", "auto")  # another pool, another entry
    assert seen[-1] == ["bfloat16", "bfloat16+ffi", "float32", "float32+ffi"]


@pytest.mark.parametrize("flags, message", [
    (("float16", "auto"), "--compute-dtype must be one of auto, float32, bfloat16, got 'float16'"),
    (("auto", "flash"), "--attention must be one of auto, jax, ffi, got 'flash'"),
])
def test_an_unknown_value_is_refused_in_one_line(tiny, flags, message):
    with pytest.raises(ValueError) as e:
        fastest.resolve(tiny, 64, *flags)
    assert str(e.value) == message


def test_a_cnn_has_no_kernel_candidate(monkeypatch):
    """The attention kernel has nothing to do in a ResNet cut: auto times only the matmul dtypes there."""
    from vitjax import resnet

    monkeypatch.setattr(attention_ffi, "available", lambda: True)
    cfg = segmenter.SegmenterConfig(resnet.ResNetConfig("cnn24"), heads.HeadConfig("linear", 7, dim=512))
    cnn = segmenter.Segmenter({}, cfg, tuple(range(7)), 64, {})
    assert set(fastest.candidates(cnn)) == {"float32", "bfloat16"}
    assert fastest.pool("auto", "auto", cnn) == ["float32", "bfloat16"]
