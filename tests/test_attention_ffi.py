"""The fused C++ attention kernel (vitjax/kernels/attention_cpu.cc through jax.ffi) against the JAX attention:
values at the token counts of 240, 480 and 960 inputs and odd ones, with and without the thread pool, gradients
through its custom_vjp, a whole ViT with Execution(attention="ffi"), and the fallback when nothing can build it.

Run from the repo root:  .venv/bin/python -m pytest -q tests/test_attention_ffi.py
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vitjax import attention, execution, heads, segmenter, vit
from vitjax.kernels import attention_ffi, build

pytestmark = pytest.mark.skipif(not attention_ffi.available(), reason=attention_ffi.status())
fused = jax.jit(attention.fused_attention)


def qkv(n, b=1, h=6, d=64, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    return tuple(jnp.asarray(scale * rng.standard_normal((b, n, h, d)), jnp.float32) for _ in range(3))


def dense64(q, k, v):
    """The float64 reference, computed in numpy."""
    q, k, v = (np.asarray(x, np.float64) for x in (q, k, v))
    s = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(q.shape[-1])
    p = np.exp(s - s.max(-1, keepdims=True))
    return np.einsum("bhqk,bkhd->bqhd", p / p.sum(-1, keepdims=True), v)


@pytest.mark.parametrize("n", [1, 2, 7, 16, 17, 47, 49, 129, 901, 3601])
def test_matches_the_jax_attention_at_every_token_count(n):
    """901 / 3601 tokens: 240 / 480 inputs; the rest cover the kernel's tails (6-row tiles, 16-key vectors,
    128-key blocks, 48-row work items). Both are within float32 rounding of float64."""
    q, k, v = qkv(n, seed=n, scale=2.0)
    ref = dense64(q, k, v)
    ours, theirs = np.asarray(fused(q, k, v)), np.asarray(attention.dense_attention(q, k, v, return_probs=False)[0])
    scale = np.abs(ref).max()
    assert np.abs(ours - ref).max() <= 1e-5 * scale
    assert np.abs(ours - ref).max() <= 4 * np.abs(theirs - ref).max() + 1e-6 * scale


def test_matches_at_960():
    """14,401 tokens (a 960 input), one head: the chunked JAX attention as the reference, float32 and bf16."""
    q, k, v = qkv(14401, h=1, seed=3)
    ref = attention.chunked_attention(q, k, v, chunk=256)
    assert np.abs(np.asarray(fused(q, k, v)) - np.asarray(ref)).max() <= 1e-5 * np.abs(np.asarray(ref)).max()
    ref16 = np.asarray(attention.chunked_attention(q, k, v, chunk=256, dtype="bfloat16"))
    ours16 = np.asarray(jax.jit(attention.fused_attention, static_argnums=3)(q, k, v, "bfloat16"))
    assert np.abs(ours16 - ref16).max() <= 2e-2 * np.abs(ref16).max()


def test_batched_and_large_scores_stay_finite():
    """Two images at once (heads of both in one call), and scores of several hundred (the online softmax's
    rescaling path): equal to float64, no overflow."""
    q, k, v = qkv(300, b=2, seed=1, scale=4.0)
    ours = np.asarray(fused(q, k, v))
    assert np.isfinite(ours).all() and np.abs(ours - dense64(q, k, v)).max() <= 1e-5 * np.abs(ours).max()


def rounded(*xs):
    return tuple(x.astype(jnp.bfloat16).astype(jnp.float32) for x in xs)


@pytest.mark.parametrize("n", [7, 49, 901, 3601])
def test_bf16_inputs_run_in_float32_or_as_bf16_dot_products(n):
    """dtype="bfloat16", against float64 on the bf16-rounded inputs (rounding q then scaling by 1/8 is scaling
    then rounding: a power of two). Widened exactly (no AVX512-BF16): within float32 rounding of it. As bf16 dot
    products: the probabilities are rounded to bf16 before they meet v, as the JAX bf16 attention rounds them, and
    the kernel is as close to float64 as that attention is. Both stay within the JAX bf16 attention's bound."""
    q, k, v = qkv(n, seed=n, scale=2.0)
    ours = np.asarray(jax.jit(attention.fused_attention, static_argnums=3)(q, k, v, "bfloat16"))
    ref = dense64(*rounded(q, k, v))
    scale = np.abs(ref).max()
    jax_bf16 = np.asarray(attention.chunked_attention(q, k, v, chunk=256, dtype="bfloat16"))
    if attention_ffi.bf16_dot_products():
        assert 1e-5 * scale < np.abs(ours - ref).max() <= 1.5 * np.abs(jax_bf16 - ref).max()
    else:
        assert np.abs(ours - ref).max() <= 1e-5 * scale
    assert np.abs(ours - jax_bf16).max() <= 2e-2 * scale


OTHER_BUILD = ("import json, numpy as np, jax, jax.numpy as jnp; from vitjax import attention; "
               "from vitjax.kernels import attention_ffi; r = np.random.default_rng(6); "
               "q, k, v = (jnp.asarray(2 * r.standard_normal((1, 901, 6, 64)), jnp.float32) for _ in range(3)); "
               "ref = attention.dense_attention(q, k, v, return_probs=False)[0]; "
               "q16, k16, v16 = (x.astype(jnp.bfloat16).astype(jnp.float32) for x in (q, k, v)); "
               "ref16 = attention.dense_attention(q16, k16, v16, return_probs=False)[0]; "
               "err = lambda a, b: float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b))); "
               "print(json.dumps({'isa': attention_ffi.isa(), 'f32': err(attention.fused_attention(q, k, v), ref), "
               "'bf16': err(attention.fused_attention(q, k, v, 'bfloat16'), ref16)}))")


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="x86 compiler flags")
@pytest.mark.parametrize("flags, not_isa", [("-mno-avx512f", "avx512"), ("-mno-avx512bf16", "avx512 + avx512-bf16")])
def test_the_narrower_vector_paths_agree(tmp_path, flags, not_isa):
    """The AVX2 path (-mno-avx512f) and the AVX-512 path without bf16 dot products (-mno-avx512bf16), built here
    through $VITJAX_KERNEL_FLAGS, whatever this CPU has: float32 and widened bf16 within float32 rounding of the
    JAX attention on the same (rounded) inputs."""
    env = dict(os.environ, VITJAX_KERNEL_FLAGS=flags, VITJAX_KERNEL_CACHE=str(tmp_path))
    done = subprocess.run([sys.executable, "-c", OTHER_BUILD], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-500:]
    got = json.loads(done.stdout.splitlines()[-1])
    assert not got["isa"].startswith(not_isa)
    assert got["f32"] <= 1e-5 and got["bf16"] <= 1e-5


def test_bf16_gradients_are_the_chunked_bf16_backward():
    q, k, v = qkv(130, b=1, h=2, seed=2)
    w = jnp.asarray(np.random.default_rng(9).standard_normal(q.shape), jnp.float32)
    loss = lambda f: (lambda *a: jnp.sum(f(*a) * w))
    ours = jax.grad(loss(lambda *a: attention.fused_attention(*a, "bfloat16")), argnums=(0, 1, 2))(q, k, v)
    ref = jax.grad(loss(lambda *a: attention.chunked_attention(*a, chunk=256, dtype="bfloat16")),
                   argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(ours, ref):
        assert np.abs(np.asarray(a) - np.asarray(b)).max() <= 3e-2 * np.abs(np.asarray(b)).max()


def test_gradients_equal_autodiff_of_the_dense_attention():
    q, k, v = qkv(130, b=1, h=2, seed=2)
    w = jnp.asarray(np.random.default_rng(9).standard_normal(q.shape), jnp.float32)
    loss = lambda f: (lambda *a: jnp.sum(f(*a) * w))
    ours = jax.grad(loss(attention.fused_attention), argnums=(0, 1, 2))(q, k, v)
    ref = jax.grad(loss(lambda *a: attention.dense_attention(*a, return_probs=False)[0]), argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(ours, ref):
        assert np.abs(np.asarray(a) - np.asarray(b)).max() <= 1e-4 * np.abs(np.asarray(b)).max()


def test_vmap_adds_a_batch_of_heads():
    q, k, v = qkv(40, b=1, seed=4)
    stacked = tuple(jnp.stack([x, 2 * x]) for x in (q, k, v))
    ours = jax.vmap(attention.fused_attention)(*stacked)
    for i in range(2):
        ref = attention.dense_attention(*(x[i] for x in stacked), return_probs=False)[0]
        assert np.abs(np.asarray(ours[i]) - np.asarray(ref)).max() <= 1e-5 * np.abs(np.asarray(ref)).max()


def test_a_vit_with_the_kernel_equals_the_jax_one():
    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=2), heads.HeadConfig("linear", 7))
    key = jax.random.key(0)
    params = {"backbone": vit.init(key, cfg.backbone), "head": heads.init(jax.random.fold_in(key, 1), cfg.head)}
    images = jax.random.normal(jax.random.key(1), (1, 120, 120, 3))
    ffi = segmenter.log_probs(params, images, cfg, execution=execution.Execution(attention="ffi"))
    ref = segmenter.log_probs(params, images, cfg, execution=execution.Execution())
    assert np.abs(np.asarray(ffi) - np.asarray(ref)).max() <= 1e-4 * np.abs(np.asarray(ref)).max()
    bf16 = execution.Execution(compute_dtype="bfloat16")  # bf16 matmuls: the kernel takes bf16 q, k, v
    ffi16 = segmenter.log_probs(params, images, cfg, execution=bf16.replace(attention="ffi"))
    ref16 = segmenter.log_probs(params, images, cfg, execution=bf16)
    assert 0 < np.abs(np.asarray(ffi16) - np.asarray(ffi)).max()  # the bf16 pipeline, not the float32 one
    assert np.abs(np.asarray(ffi16) - np.asarray(ref16)).max() <= 2e-2 * np.abs(np.asarray(ref16)).max()


def test_without_the_thread_pool_it_is_the_same():
    """XLA's intra-op pool of one thread: the calling thread does every work item."""
    code = ("import numpy as np, jax, jax.numpy as jnp; from vitjax import attention; "
            "r = np.random.default_rng(5); q, k, v = (jnp.asarray(r.standard_normal((1, 333, 6, 64)), jnp.float32) "
            "for _ in range(3)); a = attention.fused_attention(q, k, v); "
            "b = attention.dense_attention(q, k, v, return_probs=False)[0]; "
            "print(float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b))))")
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_multi_thread_eigen=false")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-500:]
    assert float(done.stdout.split()[-1]) <= 1e-5


def test_no_compiler_falls_back_to_the_jax_attention_and_says_so(tmp_path):
    code = ("from vitjax.kernels import attention_ffi; from vitjax import attention, execution; import jax.numpy as jnp; "
            "q = jnp.ones((1, 9, 6, 64)); print(attention_ffi.available()); print(attention_ffi.status()); "
            "print(attention.multi_head_attention(q, q, q, chunk=256, impl='ffi')[0].shape)")
    env = dict(os.environ, CXX="", VITJAX_KERNEL_CACHE=str(tmp_path))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-500:]
    assert done.stdout.splitlines() == [
        "False", "attention_cpu: JAX fallback (no C++ compiler found (set CXX or install g++))", "(1, 9, 6, 64)"]
    assert not list(tmp_path.iterdir())  # nothing half-built left behind


def test_the_build_is_cached_by_source_and_cpu(tmp_path, monkeypatch):
    monkeypatch.setenv("VITJAX_KERNEL_CACHE", str(tmp_path))
    a = build.library_path("attention_cpu", "g++")
    assert a.parent == tmp_path and a.name.startswith("attention_cpu-") and a.suffix == ".so"
    assert build.library_path("attention_cpu", "clang++") != a  # another compiler, another build
    monkeypatch.setattr(build, "cpu_flags", lambda: "fpu sse avx2")
    assert build.library_path("attention_cpu", "g++") != a  # another CPU, another build
