"""--compute-dtype and --attention, the two flags of every driving CLI (nav.run, nav.evaluate): what a pilot runs
with, `auto` timed on this machine by vitjax/fastest.py.

    from cli import execution_flags
    execution_flags.add_arguments(parser)          # or add_arguments(parser, "--run: ") to scope the help
    choice = fastest.resolve(model, resolution, args.compute_dtype, args.attention)
"""
from __future__ import annotations

from vitjax.fastest import ATTENTION_FLAGS, DTYPE_FLAGS


def add_arguments(parser, scope: str = "") -> None:
    parser.add_argument("--compute-dtype", choices=DTYPE_FLAGS, default="auto",
                        help=f"{scope}ViT matmuls in bfloat16 (f32 accumulation) or float32; auto (default): "
                             "whichever runs fastest here, timed at first use and cached (vitjax/fastest.py)")
    parser.add_argument("--attention", choices=ATTENTION_FLAGS, default="auto",
                        help=f"{scope}jax, or ffi (the fused C++ kernel, on the CPU); auto (default): timed "
                             "with --compute-dtype")
