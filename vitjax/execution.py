"""How a model runs, apart from what it is: matmul precision, attention blocking and compute dtype.

An `Execution` is chosen when a model is loaded, trained or put in a pilot; it is never written into a
checkpoint (a checkpoint holds the architecture: `ViTConfig`, `HeadConfig`). Frozen and hashable: a static
argument to `jax.jit` and a field of a Flax module.

    Execution()                           float32, backend-default precision, query-chunked attention
    Execution(compute_dtype="bfloat16")   bf16 matmul inputs with float32 accumulation (vitjax/matmul.py)
    Execution(precision="highest")        PyTorch-f32 parity on GPU/TPU (full-precision matmul passes)
    Execution(attention_chunk=None)       dense attention with autodiff (one (N, N) score matrix per head)
    Execution(attention="ffi")            the fused C++ attention kernel on the CPU (JAX attention elsewhere)
"""

from __future__ import annotations

import dataclasses

from vitjax import matmul

PRECISIONS = (None, "default", "high", "highest")
ATTENTIONS = ("jax", "ffi")
# Fields that checkpoints written before the split kept in their architecture record; loaders drop them.
FIELDS = ("precision", "attention_chunk", "compute_dtype")


@dataclasses.dataclass(frozen=True)
class Execution:
    # Matmul precision: None = the backend's default (full f32 on CPU; TF32/bf16 passes on GPU/TPU).
    precision: str | None = None
    # Most query rows per block of the memory-efficient attention (vitjax/attention.py); None: dense attention.
    # A sequence of up to this many tokens is one block; longer ones are split into equal blocks.
    attention_chunk: int | None = 256
    # Matmul inputs in bfloat16 with float32 accumulation and outputs; None = float32.
    compute_dtype: str | None = None
    # "jax": the attention above; "ffi": the project's fused C++ kernel for XLA:CPU (vitjax/kernels/) where it
    # builds and applies (float32 or bf16 matmuls, CPU), else the JAX attention (vitjax/kernels/attention_ffi.status() says which).
    attention: str = "jax"

    def __post_init__(self):
        if self.compute_dtype not in matmul.COMPUTE_DTYPES:
            raise ValueError(f"compute_dtype must be one of {matmul.COMPUTE_DTYPES}, got {self.compute_dtype!r}")
        if self.attention not in ATTENTIONS:
            raise ValueError(f"attention must be one of {ATTENTIONS}, got {self.attention!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.attention_chunk is not None and (not isinstance(self.attention_chunk, int) or self.attention_chunk < 1):
            raise ValueError(f"attention_chunk must be a positive int or None, got {self.attention_chunk!r}")

    def replace(self, **changes) -> "Execution":
        return dataclasses.replace(self, **changes)


DEFAULT = Execution()


def resolve(execution: Execution | None) -> Execution:
    """None -> the default execution; anything else must be an Execution."""
    if execution is None:
        return DEFAULT
    if not isinstance(execution, Execution):
        raise TypeError(f"execution must be a vitjax.execution.Execution, got {type(execution).__name__}")
    return execution

