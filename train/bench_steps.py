"""Time one train step per phase (and the eval step) at given resolutions, on whatever device jax sees.

    python -m train.bench_steps --resolution 240 480 --blocks 3 [--batch-size 1] [--steps 5] [--rounds 3] [--torch]
    python -m train.bench_steps --resolution 480 --blocks 3 --torch --bf16 --rounds 5 --json results/train_steps.json

Random backbone and data (timing does not depend on the weights); the first call (compilation) is excluded.
--torch also times the same steps in PyTorch (the reference ViT of convert/torch_reference.py + an
nn.Sequential MLP head, NLL; head phase: backbone under no_grad, Adam on the head; finetune: AdamW on all), in
the same process and thread count; --bf16 times vitjax's steps with bf16 matmul inputs too (f32 master weights).
Timing is paired: each of --rounds rounds runs --steps steps of every pipeline of every phase back to back, so a
slow moment of the machine hits all of a round; a ratio is the median of the per-round ratios, with its min-max.
--json writes the run record (command, commit, machine, date: cli/run_record.py) and per resolution
{"resolution", "patches", "forward_s", "phases": {phase: {"vitjax_s", "vitjax_patches_per_s", "vitjax_round_s"
[, "torch_s", "torch_patches_per_s", "torch_round_s", "ratio", "ratio_min", "ratio_max"] [, "vitjax_bf16_s",
"vitjax_bf16_patches_per_s", "vitjax_bf16_round_s", "bf16_over_f32"(_min, _max) (> 1: bf16 faster)
[, "bf16_ratio"(_min, _max): torch over bf16]]}}} (seconds are medians over rounds).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from train import steps
from vitjax import heads, preprocess, segmenter, vit
from cli import results_json
from vitjax.classes import CLASS_NAMES
from cli.exit_codes import EXIT_REFUSED
from vitjax.execution import Execution
from vitjax.resolution import resolution_error

HEAD = heads.HeadConfig("mlp", len(CLASS_NAMES))  # the authors' MLP head over the project's classes, both sides


def jax_stepper(phase, config, params, images, labels, compute_dtype=None):
    """A function n -> seconds per step of n jitted train steps of `phase` (compiled here, not timed)."""
    tx = steps.optimizer(phase, params)
    step = steps.make_train_step(config, tx, phase, Execution(compute_dtype=compute_dtype))
    box = {"state": steps.init_state(jax.tree.map(jnp.copy, params), tx)}
    box["state"], m = step(box["state"], images, labels)  # compile
    jax.block_until_ready(m["loss"])

    def run(n):
        t0 = time.perf_counter()
        for _ in range(n):
            box["state"], m = step(box["state"], images, labels)
        jax.block_until_ready(m["loss"])
        return (time.perf_counter() - t0) / n

    return run


def torch_stepper(phase, blocks, images, labels):
    """A function n -> seconds per PyTorch train step of `phase` on uint8 NHWC `images` and (B, R/8, R/8) labels."""
    import torch

    from convert.torch_reference import VisionTransformer, mlp_head

    backbone = VisionTransformer(depth=blocks)
    head = mlp_head(HEAD.widths)
    params = list(head.parameters()) + (list(backbone.parameters()) if phase == "finetune" else [])
    lr = steps.LR[phase]  # the paper's, as the JAX steps use
    opt = torch.optim.Adam(params, lr) if phase == "head" else torch.optim.AdamW(params, lr)
    mean = torch.from_numpy(preprocess.IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.from_numpy(preprocess.IMAGENET_STD).view(1, 3, 1, 1)
    x = (torch.from_numpy(np.array(images)).permute(0, 3, 1, 2).float() / 255 - mean) / std
    y = torch.from_numpy(np.array(labels)).long().reshape(-1)

    def one():
        with torch.set_grad_enabled(phase == "finetune"):
            tokens, _ = backbone(x)
        loss = torch.nn.functional.nll_loss(head(tokens[:, 1:].reshape(-1, HEAD.dim)), y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    one()

    def run(n):
        t0 = time.perf_counter()
        for _ in range(n):
            one()
        return (time.perf_counter() - t0) / n

    return run


def paired(times: dict[str, list[float]], a: str, b: str) -> dict:
    """Median and min-max over rounds of times[a] / times[b] (> 1: b is faster), paired by round."""
    r = np.array(times[a]) / np.array(times[b])
    return {"median": float(np.median(r)), "min": float(r.min()), "max": float(r.max())}


def phase_report(times: dict[str, list[float]], patches: int) -> dict:
    """One phase's entry: per pipeline the median seconds and patches/s, and the paired ratios."""
    out = {}
    for name, key in (("vitjax", "vitjax"), ("vitjax-bf16", "vitjax_bf16"), ("torch", "torch")):
        if name in times:
            t = float(np.median(times[name]))
            out |= {f"{key}_s": t, f"{key}_patches_per_s": patches / t, f"{key}_round_s": times[name]}
    if "torch" in times:
        r = paired(times, "torch", "vitjax")
        out |= {"ratio": r["median"], "ratio_min": r["min"], "ratio_max": r["max"]}
        if "vitjax-bf16" in times:
            r = paired(times, "torch", "vitjax-bf16")
            out |= {"bf16_ratio": r["median"], "bf16_ratio_min": r["min"], "bf16_ratio_max": r["max"]}
    if "vitjax-bf16" in times:
        r = paired(times, "vitjax", "vitjax-bf16")
        out |= {"bf16_over_f32": r["median"], "bf16_over_f32_min": r["min"], "bf16_over_f32_max": r["max"]}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.bench_steps", description=__doc__.split("\n")[0])
    parser.add_argument("--resolution", type=int, nargs="+", default=[240, 480])
    parser.add_argument("--blocks", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--steps", type=int, default=5, help="steps per pipeline per round")
    parser.add_argument("--rounds", type=int, default=3, help="rounds; every pipeline runs --steps in each")
    parser.add_argument("--torch", action="store_true", help="also time the PyTorch reference train steps")
    parser.add_argument("--bf16", action="store_true",
                        help="also time the bf16 train steps (bf16 matmul inputs, f32 master weights)")
    parser.add_argument("--json", type=Path, default=None, help="write the timings and the run record here")
    args = parser.parse_args(argv)
    # One line naming the first bad value (the old combined line did not say which).
    errors = [resolution_error(r, "--resolution") for r in args.resolution]
    errors += [f"--blocks must be 1..12, got {args.blocks}"] if not 1 <= args.blocks <= 12 else []
    errors += [f"--{n} must be >= 1, got {getattr(args, n)}" for n in ("steps", "rounds") if getattr(args, n) < 1]
    errors = [e for e in errors if e]
    if errors:
        print(f"bench_steps: error: {errors[0]}", file=sys.stderr)
        return EXIT_REFUSED
    if args.json:
        try:  # before the timing; an existing file is replaced only when it is this command's result
            results_json.check_json(args.json, "train.bench_steps", ())
        except ValueError as e:
            print(f"bench_steps: error: {e}", file=sys.stderr)
            return EXIT_REFUSED
    config = segmenter.SegmenterConfig(vit.ViTConfig(depth=args.blocks), HEAD)
    k1, k2 = jax.random.split(jax.random.key(0))
    params = {"backbone": vit.init(k1, config.backbone), "head": heads.init(k2, config.head)}
    print(f"device {jax.devices()[0].device_kind}, {args.blocks} blocks, batch {args.batch_size}, "
          f"{args.rounds} rounds of {args.steps} steps")
    rows = []
    for r in args.resolution:
        rng = np.random.default_rng(0)
        images = jnp.asarray(rng.integers(0, 256, (args.batch_size, r, r, 3), dtype=np.uint8))
        g = r // config.backbone.patch_size
        labels = jnp.asarray(rng.integers(0, HEAD.num_classes, (args.batch_size, g, g)).astype(np.int32))
        steppers = {}
        for phase in steps.PHASES:
            steppers[phase] = {"vitjax": jax_stepper(phase, config, params, images, labels)}
            if args.bf16:
                steppers[phase]["vitjax-bf16"] = jax_stepper(phase, config, params, images, labels, "bfloat16")
            if args.torch:
                steppers[phase]["torch"] = torch_stepper(phase, args.blocks, images, labels)
        times = {phase: {name: [] for name in s} for phase, s in steppers.items()}
        for _ in range(args.rounds):  # interleaved: a slow moment of the machine hits every pipeline of a round
            for phase, s in steppers.items():
                for name, run in s.items():
                    times[phase][name].append(run(args.steps))
        ev = jax.jit(lambda p, x: segmenter.log_probs(p, x, config))
        jax.block_until_ready(ev(params, images))
        t0 = time.perf_counter()
        for _ in range(args.steps):
            out = ev(params, images)
        jax.block_until_ready(out)
        fwd = (time.perf_counter() - t0) / args.steps
        patches = args.batch_size * g**2
        phases = {phase: phase_report(t, patches) for phase, t in times.items()}
        print(f"{r}x{r}: head step {phases['head']['vitjax_s'] * 1e3:.1f} ms, finetune step "
              f"{phases['finetune']['vitjax_s'] * 1e3:.1f} ms, forward {fwd * 1e3:.1f} ms")
        for phase, p in phases.items():
            if args.bf16:
                print(f"  {phase}: bf16 step {p['vitjax_bf16_s'] * 1e3:.1f} ms ({p['bf16_over_f32']:.2f}x float32, "
                      f"{p['bf16_over_f32_min']:.2f}-{p['bf16_over_f32_max']:.2f})")
            if args.torch:
                print(f"  {phase}: vitjax {p['vitjax_patches_per_s']:,.0f} patches/s, torch "
                      f"{p['torch_patches_per_s']:,.0f} patches/s, ratio {p['ratio']:.2f} "
                      f"({p['ratio_min']:.2f}-{p['ratio_max']:.2f})")
        rows.append({"resolution": r, "patches": patches, "forward_s": fwd, "phases": phases})
    if args.json:
        report = {"device": jax.devices()[0].device_kind, "blocks": args.blocks, "batch_size": args.batch_size,
                  "steps": args.steps, "rounds": args.rounds, "rows": rows}
        results_json.write_json(args.json, report, "train.bench_steps", argv)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
