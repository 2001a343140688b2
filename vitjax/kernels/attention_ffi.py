"""The fused attention kernel (attention_cpu.cc) as a JAX function on the CPU.

    from vitjax.kernels import attention_ffi
    if attention_ffi.available():               # built for this CPU and registered with jax.ffi
        out, lse = attention_ffi.forward(qh, kh, vh)   # (..., N, D) float32, q already scaled; lse (..., N)

Forward only: vitjax/attention.py pairs it with the JAX flash-attention backward through custom_vjp.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from vitjax.kernels import build

KERNEL = "attention_cpu"
TARGET = "vitjax_attention_f32"


@functools.lru_cache(maxsize=None)
def available() -> bool:
    """Whether the kernel runs here: the backend is the CPU and the library built and registered."""
    if jax.default_backend() != "cpu":
        return False
    lib = build.load(KERNEL)
    if lib is None:
        return False
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.VitjaxAttentionF32), platform="cpu")
    return True


def status() -> str:
    """One line for logs and results JSONs: which attention runs, and why."""
    if jax.default_backend() != "cpu":
        return f"{KERNEL}: JAX attention (backend {jax.default_backend()}, the kernel is for the CPU)"
    return build.status(KERNEL)


def forward(qh, kh, vh):
    """softmax(q k^T) v and each row's log-sum-exp; q, k, v (..., N, D) float32, q scaled, D a multiple of 16."""
    if not available():
        raise RuntimeError(status())
    shapes = (jax.ShapeDtypeStruct(qh.shape, jnp.float32), jax.ShapeDtypeStruct(qh.shape[:-1], jnp.float32))
    call = jax.ffi.ffi_call(TARGET, shapes, vmap_method="broadcast_all")
    return call(qh.astype(jnp.float32), kh.astype(jnp.float32), vh.astype(jnp.float32))
