"""Where the time of a CNN cut goes: each of its convolutions timed alone, as vitjax runs it, as XLA's convolution
runs it and as PyTorch runs it, beside both frameworks' whole backbones.

    python -m nav.bench.profile_cnn --cnns cnn24 cnn32 --resolutions 240 480 --json results/profile_cnn.json

For each cut and resolution R, the convolutions are read off the module itself (every `resnet.Conv` call while the
backbone is traced at R x R), grouped by shape with how many times one frame runs each. In each of --rounds rounds
every piece runs --reps times back to back (its per-round median), and a piece's time is the median over rounds, so
all pieces are measured in the same moments of the machine:
  vitjax     resnet.conv2d, what the cut runs (a 1x1 as one matmul over the strided pixels, the rest as
             jax.lax.conv_general_dilated)
  xla_conv   jax.lax.conv_general_dilated for every shape (for a 1x1: what the cut would run without the matmul)
  torch      torch.nn.functional.conv2d on the same shape, NCHW, at torch's default threads
  backbone   the whole ResNetBackbone (vitjax, jitted) and nav.bench's PyTorch reference cut, random weights
Per kind (stem, 3x3, 1x1, each with its stride) the row sums count x time for the three; "rest" is the backbone minus
its convolutions (BatchNorm, ReLU, max pool, residual adds, cnn32's transposed upsample). A piece timed alone pays
its framework's per-call dispatch, which a compiled backbone does not (JAX's is the larger: vitjax's rest can come
out below 0), and XLA fuses BatchNorm and ReLU into the backbone's convolutions. GFLOP/s count 2 k^2 Cin
Cout per output pixel. --json writes the run record (cli/run_record.py) and the rows. Bad input: one line, exit 2.
"""

from __future__ import annotations

import collections
import sys
import time
from pathlib import Path

import numpy as np

from cli.one_line_parser import OneLineParser
from cli import results_json
from cli.exit_codes import EXIT_REFUSED
from vitjax import resnet
from vitjax.resolution import resolution_error

MODULE = "nav.bench.profile_cnn"
IMPLS = ("vitjax", "xla_conv", "torch")


def conv_shapes(arch: str, r: int) -> list[dict]:
    """The cut's convolutions at R x R, in order of first use: {"kernel", "stride", "padding", "input" (H, W, Cin),
    "cout", "count"}, one entry per distinct shape."""
    import flax.linen as nn
    import jax
    import jax.numpy as jnp

    cfg = resnet.ResNetConfig(arch)
    calls = collections.Counter()

    def record(next_fun, args, kwargs, context):
        m = context.module
        if isinstance(m, resnet.Conv) and context.method_name == "__call__":
            calls[(m.kernel_size, m.stride, m.padding, tuple(args[0].shape[1:]), m.features)] += 1
        return next_fun(*args, **kwargs)

    variables = jax.eval_shape(resnet.init, jax.random.key(0), cfg)
    with nn.intercept_methods(record):
        jax.eval_shape(lambda v, x: resnet.ResNetBackbone(cfg).apply(v, x), variables,
                       jax.ShapeDtypeStruct((1, r, r, 3), jnp.float32))
    return [{"kernel": k, "stride": s, "padding": p, "input": list(hwc), "cout": cout, "count": n}
            for (k, s, p, hwc, cout), n in calls.items()]


def kind(conv: dict) -> str:
    name = "stem" if conv["input"][2] == 3 else f"{conv['kernel']}x{conv['kernel']}"
    return name + (f"/{conv['stride']}" if conv["stride"] != 1 else "")


def gflop(conv: dict) -> float:
    h, w, cin = conv["input"]
    oh = (h + 2 * conv["padding"] - conv["kernel"]) // conv["stride"] + 1
    ow = (w + 2 * conv["padding"] - conv["kernel"]) // conv["stride"] + 1
    return 2 * oh * ow * conv["kernel"] ** 2 * cin * conv["cout"] / 1e9


def conv_pieces(conv: dict) -> dict:
    """{impl: a function running this convolution once} for the three implementations."""
    import jax
    import torch
    import torch.nn.functional as F

    h, w, cin = conv["input"]
    k, s, p = conv["kernel"], conv["stride"], conv["padding"]
    x = jax.random.normal(jax.random.key(0), (1, h, w, cin))
    kernel = jax.random.normal(jax.random.key(1), (k, k, cin, conv["cout"]))
    ours = jax.jit(lambda x, kernel: resnet.conv2d(x, kernel, s, p))
    xla = jax.jit(lambda x, kernel: jax.lax.conv_general_dilated(x, kernel, (s, s), [(p, p)] * 2,
                                                                 dimension_numbers=("NHWC", "HWIO", "NHWC")))
    xt, kt = torch.randn(1, cin, h, w), torch.randn(conv["cout"], cin, k, k)
    return {"vitjax": lambda: ours(x, kernel).block_until_ready(),
            "xla_conv": lambda: xla(x, kernel).block_until_ready(),
            "torch": lambda: F.conv2d(xt, kt, stride=s, padding=p)}


def backbone_pieces(arch: str, r: int) -> dict:
    import jax
    import torch

    from nav.bench import models as bench_models

    cfg = resnet.ResNetConfig(arch)
    variables = resnet.init(jax.random.key(0), cfg)
    apply = jax.jit(lambda v, x: resnet.ResNetBackbone(cfg).apply(v, x))
    x = jax.random.normal(jax.random.key(2), (1, r, r, 3))
    net, _ = bench_models.torch_network(arch)
    xt = torch.randn(1, 3, r, r)
    return {"vitjax": lambda: apply(variables, x).block_until_ready(), "torch": lambda: net(xt)}


def timed_rounds(pieces: dict, reps: int, rounds: int) -> dict:
    """{name: median over rounds of the per-round median seconds}; every piece runs once first (compiles)."""
    import torch

    for fn in pieces.values():
        fn()
    per_round = {name: [] for name in pieces}
    with torch.no_grad():
        for _ in range(rounds):
            for name, fn in pieces.items():
                times = []
                for _ in range(reps):
                    t0 = time.perf_counter()
                    fn()
                    times.append(time.perf_counter() - t0)
                per_round[name].append(float(np.median(times)))
    return {name: float(np.median(ts)) for name, ts in per_round.items()}


def profile_row(arch: str, r: int, reps: int, rounds: int) -> dict:
    convs = conv_shapes(arch, r)
    pieces = {f"backbone/{impl}": fn for impl, fn in backbone_pieces(arch, r).items()}
    for i, conv in enumerate(convs):
        pieces |= {f"{i}/{impl}": fn for impl, fn in conv_pieces(conv).items()}
    times = timed_rounds(pieces, reps, rounds)
    kinds = {}
    for i, conv in enumerate(convs):
        conv["ms"] = {impl: times[f"{i}/{impl}"] * 1e3 for impl in IMPLS}
        conv["gflop"] = gflop(conv)
        group = kinds.setdefault(kind(conv), {"count": 0, "gflop": 0.0, **{f"{impl}_ms": 0.0 for impl in IMPLS}})
        group["count"] += conv["count"]
        group["gflop"] += conv["count"] * conv["gflop"]
        for impl in IMPLS:
            group[f"{impl}_ms"] += conv["count"] * conv["ms"][impl]
    for group in kinds.values():
        group |= {f"{impl}_gflops": group["gflop"] / (group[f"{impl}_ms"] / 1e3) for impl in IMPLS}
    backbone = {impl: times[f"backbone/{impl}"] * 1e3 for impl in ("vitjax", "torch")}
    conv_ms = {impl: sum(g[f"{impl}_ms"] for g in kinds.values()) for impl in ("vitjax", "torch")}
    return {"arch": arch, "resolution": r, "backbone_ms": backbone, "conv_ms": conv_ms,
            "rest_ms": {impl: backbone[impl] - conv_ms[impl] for impl in backbone},
            "backbone_ratio": backbone["torch"] / backbone["vitjax"], "kinds": kinds, "convs": convs}


def table(rows) -> str:
    lines = [f"{'cut':<6} {'R':>4} {'kind':<7} {'n':>3} {'GFLOP':>6} " + " ".join(f"{i + ' ms':>12}" for i in IMPLS)
             + " " + " ".join(f"{i + ' GF/s':>14}" for i in IMPLS)]
    for row in rows:
        for name, g in row["kinds"].items():
            lines.append(f"{row['arch']:<6} {row['resolution']:>4} {name:<7} {g['count']:>3} {g['gflop']:>6.2f} "
                         + " ".join(f"{g[i + '_ms']:>12.1f}" for i in IMPLS) + " "
                         + " ".join(f"{g[i + '_gflops']:>14.0f}" for i in IMPLS))
        b, rest = row["backbone_ms"], row["rest_ms"]
        lines.append(f"{row['arch']:<6} {row['resolution']:>4} backbone: vitjax {b['vitjax']:.1f} ms (rest "
                     f"{rest['vitjax']:.1f}), torch {b['torch']:.1f} ms (rest {rest['torch']:.1f}); torch / vitjax "
                     f"{row['backbone_ratio']:.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = OneLineParser("profile_cnn", prog="python -m " + MODULE, description=__doc__.split("\n")[0])
    p.add_argument("--cnns", nargs="+", default=list(resnet.ARCHS), help=f"cuts, of {resnet.ARCHS}")
    p.add_argument("--resolutions", type=int, nargs="+", default=[240, 480])
    p.add_argument("--reps", type=int, default=3, help="calls per piece per round (their median)")
    p.add_argument("--rounds", type=int, default=5, help="rounds over all pieces (the median over rounds)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    errors = [resolution_error(r, "--resolutions") for r in args.resolutions]
    errors += [f"--resolutions: cnn32 needs a multiple of 16, got {r}" for r in args.resolutions
               if "cnn32" in args.cnns and r % 16]
    errors += [f"--cnns: unknown cut {a!r}, not one of {resnet.ARCHS}" for a in args.cnns if a not in resnet.ARCHS]
    errors += [f"--{n} must be >= 1, got {getattr(args, n)}" for n in ("reps", "rounds") if getattr(args, n) < 1]
    errors = [e for e in errors if e]
    if not errors and args.json:
        errors = [e for e in [results_json.json_error(args.json, MODULE)] if e]
    if errors:
        print(f"profile_cnn: error: {errors[0]}", file=sys.stderr)
        return EXIT_REFUSED
    rows = [profile_row(arch, r, args.reps, args.rounds) for arch in args.cnns for r in args.resolutions]
    print(table(rows))
    if args.json:
        results_json.write_json(args.json, {"reps": args.reps, "rounds": args.rounds, "rows": rows}, MODULE, argv)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
