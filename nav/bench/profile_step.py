"""Where the time of one `nav.step` goes: the ViT pipeline timed whole and in parts, matmul against the rest.

    python -m nav.bench.profile_step --depths 1 3 --resolutions 240 480 --json results/profile_step.json
    python -m nav.bench.profile_step --depths 1 --resolutions 480 --bf16 --attention-chunk 128     # one setting
    python -m nav.bench.profile_step --depths 1 3 --resolutions 240 480 --ffi --json results/profile_step_ffi.json

For each ViT depth and resolution R (N = (R/8)^2 + 1 tokens), every part of the per-frame pipeline is compiled
and timed on its own with the shapes it has inside `nav.step`: in each of --rounds rounds every piece (and the whole
step, and the square matmul) runs --reps times back to back, and a piece's time is the median over rounds of its
per-round medians, so the parts and the whole are measured in the same moments of the machine:
  patch_embed   the (N-1, 192) x (192, 384) patch projection matmul
  dense         per block: qkv (N, 384) x (384, 1152), proj (384, 384), fc1 (384, 1536), fc2 (1536, 384)
  head          the MLP head's matmuls over the N-1 patch tokens
  attention_mm  the two matmuls of the query-chunked attention (scores, then scores x values), block by block
  softmax       attention whole (vitjax/attention.py) minus attention_mm: max, exp, sum, division
  layernorm     2 per block + the final norm, (N, 384)
  gelu          per block, (N, 1536) exact GELU
  rest          the whole nav.step minus the parts: resize and normalise, residual adds, casts, reshapes, the
                argmax and the controller, and whatever XLA fuses differently in the whole program
Each part's time is multiplied by how often one frame runs it. "matmul" sums patch_embed, dense, head and
attention_mm; its share of the whole step, and the matmuls' achieved GFLOP/s against a 2048x2048 matmul of the
same dtype (f32, or bf16 inputs with f32 accumulation) timed in the same run, say how much of the step the
matrix units could still save. --bf16 profiles the bf16 pipeline (Execution(compute_dtype="bfloat16")) instead; --ffi the pipeline with the
fused C++ attention kernel (Execution(attention="ffi")), whose one call does both matmuls and the softmax: its
whole time is then attention_mm, and softmax is 0. Every row also gives the attention whole ("attention": its
implementation, time, share of the step, GFLOP/s over its two matmuls' 4 N^2 384 FLOPs a block) beside the
dense matmuls' GFLOP/s and the square matmul's, the rates the issue's 70% target compares.
--json writes the run record (cli/run_record.py) and the rows. Bad input: one line, exit code 2.
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path

import numpy as np

from nav.bench import models as bench_models
from nav.bench import pipelines
from cli.one_line_parser import OneLineParser
from cli import results_json
from cli.exit_codes import EXIT_REFUSED
from vitjax import attention, execution as execution_lib, layers, matmul, vit
from vitjax.resolution import resolution_error

MODULE = "nav.bench.profile_step"

PARTS = ("patch_embed", "dense", "head", "attention_mm", "softmax", "layernorm", "gelu", "rest")
MATMUL_PARTS = ("patch_embed", "dense", "head", "attention_mm")
SQUARE = 2048  # the reference matmul's size, as nav.bench's rounds use


def timer(fn, args):
    """A function reps -> median seconds of jitted fn(*args) over reps calls; compiled (called once) here."""
    import jax

    jax.block_until_ready(fn(*args))

    def run(reps: int) -> float:
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    return run


def attention_matmuls(q, k, v, chunk, dtype):
    """The chunked attention's two matmuls per query block, without the softmax between them."""
    import jax

    n = q.shape[2]
    n_blocks, size = attention.balanced_blocks(n, chunk) if chunk else (1, n)
    mm = functools.partial(matmul.einsum, dtype=dtype)

    def block(qi):
        return mm("bhqk,bhkd->bhqd", mm("bhqd,bhkd->bhqk", qi, k), v)

    if n_blocks == 1:
        return block(q)
    return jax.lax.map(block, attention.to_blocks(q, n_blocks, size))


def profile_row(depth: int, r: int, compute_dtype, chunk, reps: int, rounds: int, impl: str = "jax") -> dict:
    import jax
    import jax.numpy as jnp

    cfg = vit.ViTConfig(depth=depth)
    n, d, m = 1 + (r // cfg.patch_size) ** 2, cfg.dim, cfg.mlp_dim
    key = jax.random.key(0)
    rnd = lambda *shape: jax.random.normal(jax.random.fold_in(key, len(shape) * 1000 + shape[-1]), shape)  # noqa: E731
    cast = (lambda w: w.astype(compute_dtype)) if compute_dtype else (lambda w: w)  # kernels are cast once (nav.pilot)
    mm = jax.jit(lambda x, w: matmul.einsum("nk,kd->nd", x, w, dtype=compute_dtype))
    widths = bench_models.head_config(depth).widths
    x, x_mlp = rnd(n, d), rnd(n, m)
    q, k, v = (rnd(1, cfg.num_heads, n, cfg.head_dim) * 0.1 for _ in range(3))
    whole_attention = jax.jit(lambda q, k, v: attention.multi_head_attention(
        q.transpose(0, 2, 1, 3), k.transpose(0, 2, 1, 3), v.transpose(0, 2, 1, 3), chunk=chunk, dtype=compute_dtype,
        impl=impl)[0])
    ln = jax.jit(lambda x: (x - x.mean(-1, keepdims=True)) * jax.lax.rsqrt(x.var(-1, keepdims=True) + cfg.ln_eps))
    square = jnp.ones((SQUARE, SQUARE), compute_dtype or jnp.float32)
    run = _step(depth, r, compute_dtype, chunk, impl)
    # (timer, calls per frame) of every measured piece; "attention" is the whole attention, split below
    pieces = {
        "patch_embed": [(timer(mm, (rnd(n - 1, 3 * cfg.patch_size**2), cast(rnd(3 * cfg.patch_size**2, d)))), 1)],
        "dense": [(timer(mm, (a, cast(rnd(*w)))), depth) for a, w in ((x, (d, 3 * d)), (x, (d, d)), (x, (d, m)),
                                                                      (x_mlp, (m, d)))],
        "head": [(timer(mm, (rnd(n - 1, a), cast(rnd(a, b)))), 1) for a, b in zip(widths[:-1], widths[1:])],
        "attention_mm": [(timer(jax.jit(lambda q, k, v: attention_matmuls(q, k, v, chunk, compute_dtype)),
                                (q, k, v)), depth)],
        "attention": [(timer(whole_attention, (q, k, v)), depth)],
        "layernorm": [(timer(ln, (x,)), 2 * depth + 1)],
        "gelu": [(timer(jax.jit(layers.gelu), (x_mlp,)), depth)],
        "step": [(timer(lambda: run(), ()), 1)],
        "square": [(timer(jax.jit(lambda a: jnp.matmul(a, a, preferred_element_type=jnp.float32)), (square,)), 1)],
    }
    per_round = {name: [] for name in pieces}
    for _ in range(rounds):  # every piece in every round: a slow moment of the machine hits all of them
        for name, timed in pieces.items():
            per_round[name].append(sum(t(reps) * calls for t, calls in timed))
    med = {name: float(np.median(v)) for name, v in per_round.items()}
    whole = med["step"]
    times = {p: med[p] for p in ("patch_embed", "dense", "head", "attention_mm")}
    times["softmax"] = max(med["attention"] - med["attention_mm"], 0.0)
    if impl == "ffi":  # one kernel call: the matmuls and the softmax are not apart
        times |= {"attention_mm": med["attention"], "softmax": 0.0}
    times |= {p: med[p] for p in ("layernorm", "gelu")}
    parts_sum = sum(times.values())  # above `whole` when the parts' own call overheads dominate (tiny inputs)
    times["rest"] = max(whole - parts_sum, 0.0)
    flops = bench_models.model_flops(depth, r)
    mm_time = sum(times[p] for p in MATMUL_PARTS)
    attention_flops = depth * 4 * n * n * d  # q k^T and p v, all heads
    dense_flops = depth * 2 * n * (3 * d * d + d * d + 2 * d * m)
    return {"depth": depth, "resolution": r, "tokens": n, "compute_dtype": compute_dtype or "float32",
            "attention_chunk": chunk, "step_s": whole, "parts_s": times, "parts_sum_s": parts_sum,
            "attention": {"impl": impl, "status": _impl_status(impl), "s": med["attention"],
                          "share": med["attention"] / whole, "gflops": attention_flops / med["attention"] / 1e9},
            "dense_gflops": dense_flops / times["dense"] / 1e9,
            "round_s": per_round, "shares": {p: t / whole for p, t in times.items()},
            "matmul_share": mm_time / whole, "matmul_gflops": flops / mm_time / 1e9, "step_gflops": flops / whole / 1e9,
            "square_matmul_gflops": 2 * SQUARE**3 / med["square"] / 1e9}


def _impl_status(impl: str) -> str:
    from vitjax.kernels import attention_ffi

    return attention_ffi.status() if impl == "ffi" else "jax"


def _step(depth, r, compute_dtype, chunk, impl="jax"):
    """nav.bench's vitjax pipeline (`nav.step` on the bundled frame, random weights of seed 0) with attention
    blocks of `chunk` queries: a function running one frame."""
    import dataclasses

    import jax

    from vitjax import nav, segmenter
    from vitjax.classes import CLASS_NAMES

    cfg = bench_models.segmenter_config(depth)
    model = segmenter.Segmenter(segmenter.init(jax.random.key(0), cfg), cfg, CLASS_NAMES, r, {})
    model = dataclasses.replace(model, execution=execution_lib.Execution(attention_chunk=chunk))
    pilot = nav.pilot(model, task=pipelines.CONTROL.task, resolution=r, compute_dtype=compute_dtype, attention=impl)
    frame, phi = jax.device_put(pipelines.frame()), nav.initial_state()
    return lambda: jax.block_until_ready(nav.step(pilot, frame, phi))


def table(rows) -> str:
    head = f"{'model':<6} {'R':>4} {'dtype':>8} {'step ms':>8} " + " ".join(f"{p:>12}" for p in PARTS)
    lines = [head + f" {'matmul':>7} {'mm GF/s':>8} {'sq GF/s':>8} {'parts/step':>10} {'attn':>4} {'attn GF/s':>9}"
                    f" {'dense GF/s':>10}"]
    for row in rows:
        lines.append(f"vit{row['depth']:<3} {row['resolution']:>4} {row['compute_dtype']:>8} {row['step_s'] * 1e3:>8.1f} "
                     + " ".join(f"{row['shares'][p]:>11.0%} " for p in PARTS)
                     + f" {row['matmul_share']:>6.0%} {row['matmul_gflops']:>8.0f} {row['square_matmul_gflops']:>8.0f}"
                     f" {row['parts_sum_s'] / row['step_s']:>10.0%} {row['attention']['impl']:>4}"
                     f" {row['attention']['gflops']:>9.0f} {row['dense_gflops']:>10.0f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = OneLineParser("profile_step", prog="python -m " + MODULE, description=__doc__.split("\n")[0])
    p.add_argument("--depths", type=int, nargs="+", default=[1, 3])
    p.add_argument("--resolutions", type=int, nargs="+", default=[240, 480])
    p.add_argument("--bf16", action="store_true", help="profile the bf16 pipeline instead of float32")
    p.add_argument("--ffi", action="store_true", help="profile with the fused C++ attention kernel")
    p.add_argument("--attention-chunk", type=int, default=execution_lib.DEFAULT.attention_chunk,
                   help=f"query rows per attention block (default {execution_lib.DEFAULT.attention_chunk})")
    p.add_argument("--reps", type=int, default=3, help="calls per piece per round (their median)")
    p.add_argument("--rounds", type=int, default=5, help="rounds over all pieces (the median over rounds)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    errors = [resolution_error(r, "--resolutions") for r in args.resolutions]
    errors += [f"--depths: a ViT depth must be 1..12, got {d}" for d in args.depths if not 1 <= d <= 12]
    errors += [f"--{n.replace('_', '-')} must be >= 1, got {getattr(args, n)}" for n in ("reps", "rounds", "attention_chunk")
               if getattr(args, n) < 1]
    errors = [e for e in errors if e]
    if not errors and args.json:
        errors = [e for e in [results_json.json_error(args.json, MODULE)] if e]
    if errors:
        print(f"profile_step: error: {errors[0]}", file=sys.stderr)
        return EXIT_REFUSED
    dtype = "bfloat16" if args.bf16 else None
    impl = "ffi" if args.ffi else "jax"
    rows = [profile_row(depth, r, dtype, args.attention_chunk, args.reps, args.rounds, impl) for depth in args.depths
            for r in args.resolutions]
    print(table(rows))
    if args.json:
        results_json.write_json(args.json, {"reps": args.reps, "rounds": args.rounds, "rows": rows}, MODULE, argv)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
