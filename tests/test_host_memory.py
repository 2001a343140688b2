"""vitjax.host_memory: after reuse_freed_memory(), a large block freed and allocated again comes back from the heap
without page faults; with glibc's defaults every round faults its pages in again.

Run from the repo root:  .venv/bin/python -m pytest -q tests/test_host_memory.py
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")

ROUNDS = ("import ctypes, json, resource, sys; from vitjax import host_memory; "
          "kept = host_memory.reuse_freed_memory() if sys.argv[1] == 'reuse' else None; "
          "libc = ctypes.CDLL('libc.so.6'); libc.malloc.restype = ctypes.c_void_p; "
          "libc.free.argtypes = [ctypes.c_void_p]; size = 64 << 20; faults = []\n"
          "for _ in range(3):\n"
          "    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt; p = libc.malloc(size); "
          "ctypes.memset(p, 1, size); faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before); "
          "libc.free(p)\n"
          "print(json.dumps({'kept': kept, 'faults': faults, 'status': host_memory.status()}))")


def rounds(mode: str) -> dict:
    done = subprocess.run([sys.executable, "-c", ROUNDS, mode], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-500:]
    return json.loads(done.stdout)


def test_a_freed_block_is_reused_without_page_faults():
    pages = (64 << 20) // 4096
    default, reuse = rounds("default"), rounds("reuse")
    assert all(f >= pages // 2 for f in default["faults"])  # every round maps fresh pages
    assert reuse["kept"] is True and reuse["faults"][0] >= pages // 2  # the first round still faults them in
    assert all(f < pages // 50 for f in reuse["faults"][1:])  # later rounds reuse them
    assert default["status"] == "host memory: glibc defaults (reuse_freed_memory not called)"
    assert reuse["status"] == "host memory: freed blocks kept for reuse (glibc mmap and trim thresholds raised)"


def test_nav_pilot_turns_it_on():
    code = ("import jax; from vitjax import host_memory, nav, segmenter, vit, heads; "
            "cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=1), heads.HeadConfig('linear', 7)); "
            "m = segmenter.Segmenter(segmenter.init(jax.random.key(0), cfg), cfg, tuple('abcdefg'), 64, {}); "
            "print(host_memory.status()); nav.pilot(m); print(host_memory.status())")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-500:]
    assert done.stdout.splitlines()[-2:] == [
        "host memory: glibc defaults (reuse_freed_memory not called)",
        "host memory: freed blocks kept for reuse (glibc mmap and trim thresholds raised)"]
