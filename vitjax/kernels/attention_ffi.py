"""The fused attention kernel (attention_cpu.cc) as a JAX function on the CPU.

    from vitjax.kernels import attention_ffi
    if attention_ffi.available():               # built for this CPU and registered with jax.ffi
        out, lse = attention_ffi.forward(qh, kh, vh)   # (..., N, D) float32, q already scaled; lse (..., N)
        out, lse = attention_ffi.forward(qh, kh, vh, "bfloat16")   # inputs rounded to bf16, float32 accumulation
    attention_ffi.isa()   # the vector path this CPU's build runs, e.g. "avx512 + avx512-bf16 dot products"

Forward only: vitjax/attention.py pairs it with the JAX flash-attention backward through custom_vjp.
"""
from __future__ import annotations

import ctypes
import functools

import jax
import jax.numpy as jnp

from vitjax.kernels import build

KERNEL = "attention_cpu"
TARGETS = {None: ("vitjax_attention_f32", "VitjaxAttentionF32"),  # compute dtype -> (FFI target, C symbol)
           "bfloat16": ("vitjax_attention_bf16", "VitjaxAttentionBF16")}


@functools.lru_cache(maxsize=None)
def available() -> bool:
    """Whether the kernel runs here: the backend is the CPU and the library built and registered."""
    if jax.default_backend() != "cpu":
        return False
    lib = build.load(KERNEL)
    if lib is None:
        return False
    for target, symbol in TARGETS.values():
        jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return True


def status() -> str:
    """One line for logs and results JSONs: which attention runs, and why."""
    if jax.default_backend() != "cpu":
        return f"{KERNEL}: JAX attention (backend {jax.default_backend()}, the kernel is for the CPU)"
    line = build.status(KERNEL)
    return f"{line}, {isa()}" if available() else line


def forward(qh, kh, vh, dtype: str | None = None):
    """softmax(q k^T) v and each row's log-sum-exp, float32; q, k, v (..., N, D), q scaled, D a multiple of 16;
    dtype None: the inputs as float32, "bfloat16": rounded to bf16 (bf16 dot products where the CPU has them, else
    widened exactly to float32; `bf16_dot_products()` says which)."""
    if not available():
        raise RuntimeError(status())
    shapes = (jax.ShapeDtypeStruct(qh.shape, jnp.float32), jax.ShapeDtypeStruct(qh.shape[:-1], jnp.float32))
    call = jax.ffi.ffi_call(TARGETS[dtype][0], shapes, vmap_method="broadcast_all")
    as_input = jnp.float32 if dtype is None else jnp.bfloat16
    return call(qh.astype(as_input), kh.astype(as_input), vh.astype(as_input))


def isa() -> str | None:
    """The vector path the built kernel runs ("avx512 + avx512-bf16 dot products", "avx512", "avx2 + fma",
    "generic vectors"), None where it did not build."""
    lib = build.load(KERNEL)
    if lib is None:
        return None
    fn = lib.vitjax_attention_isa
    fn.restype = ctypes.c_char_p
    return fn().decode()


def bf16_dot_products() -> bool:
    """Whether bf16 inputs run as bf16 dot products (probabilities rounded to bf16 before they meet v, as the JAX
    bf16 attention does), rather than widened exactly to float32."""
    return (isa() or "").endswith("bf16 dot products")
