"""`auto` by measurement (vitjax/fastest.py): a measured winner among the candidates this machine runs, cached
per machine and model, re-measured when the CPU differs, a broken cache ignored.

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
    expected = {"float32", "bfloat16"} | ({"float32+ffi"} if attention_ffi.available() else set())
    assert set(first["ms"]) == expected and not first["cached"]
    assert first["winner"] == min(first["ms"], key=first["ms"].get)
    assert (first["compute_dtype"], first["attention"]) == fastest.CANDIDATES[first["winner"]]
    again = fastest.choose(tiny, 64)
    assert again["cached"] and again["winner"] == first["winner"] and again["ms"] == first["ms"]
    monkeypatch.setattr(build, "cpu_flags", lambda: "another cpu")
    assert not fastest.choose(tiny, 64, rounds=1)["cached"]  # another machine measures again
    assert len(json.loads((tmp_path / "fastest.json").read_text())) == 2


def test_a_broken_cache_is_measured_over(tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("VITJAX_KERNEL_CACHE", str(tmp_path))
    (tmp_path / "fastest.json").write_text("{not json")
    choice = fastest.choose(tiny, 64, rounds=1)
    assert not choice["cached"] and choice["winner"] in fastest.CANDIDATES
    assert json.loads((tmp_path / "fastest.json").read_text())  # rewritten whole
