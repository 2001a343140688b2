"""Time one train step per phase (and the eval step) at given resolutions, on whatever device jax sees.

    python -m train.bench_steps --resolution 240 480 --blocks 3 [--batch-size 1] [--steps 5] [--torch] [--json F]
    python -m train.bench_steps --resolution 480 --blocks 3 --torch --bf16 --json results/train_steps.json   # README

Random backbone and data (timing does not depend on the weights); the first call (compilation) is excluded.
--torch also times the same steps in PyTorch (the reference ViT of convert/torch_reference.py + an
nn.Sequential MLP head, NLL; head phase: backbone under no_grad, Adam on the head; finetune: AdamW on all), in
the same process and thread count, and prints patches/s of both and their ratio. --json writes the run record
(command, commit, machine, date: vitjax/run_record.py) and per resolution {"resolution", "patches", "forward_s",
"phases": {phase: {"vitjax_s", "vitjax_patches_per_s"[, "torch_s", "torch_patches_per_s", "ratio"]
[, "vitjax_bf16_s", "vitjax_bf16_patches_per_s"]}}}. --bf16 times the steps with bf16 matmul inputs too.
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
from vitjax import heads, preprocess, run_record, segmenter, vit
from vitjax.classes import CLASS_NAMES
from vitjax.cli_exit import EXIT_REFUSED
from vitjax.execution import Execution
from vitjax.resolution import resolution_error

HEAD = heads.HeadConfig("mlp", len(CLASS_NAMES))  # the authors' MLP head over the project's classes, both sides


def time_phase(phase, config, params, images, labels, n, compute_dtype=None):
    tx = steps.optimizer(phase, params)
    step = steps.make_train_step(config, tx, phase, Execution(compute_dtype=compute_dtype))
    state = steps.init_state(jax.tree.map(jnp.copy, params), tx)
    state, m = step(state, images, labels)  # compile
    jax.block_until_ready(m["loss"])
    t0 = time.perf_counter()
    for _ in range(n):
        state, m = step(state, images, labels)
    jax.block_until_ready(m["loss"])
    return (time.perf_counter() - t0) / n


def time_torch(phase, blocks, images, labels, n):
    """Seconds per PyTorch train step of `phase` on uint8 NHWC `images` and (B, R/8, R/8) `labels`."""
    import torch

    from convert.torch_reference import VisionTransformer, mlp_head

    backbone = VisionTransformer(depth=blocks)
    head = mlp_head(HEAD.widths)
    params = list(head.parameters()) + (list(backbone.parameters()) if phase == "finetune" else [])
    opt = torch.optim.Adam(params, 1e-3) if phase == "head" else torch.optim.AdamW(params, 1e-4)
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
    t0 = time.perf_counter()
    for _ in range(n):
        one()
    return (time.perf_counter() - t0) / n


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.bench_steps", description=__doc__.split("\n")[0])
    parser.add_argument("--resolution", type=int, nargs="+", default=[240, 480])
    parser.add_argument("--blocks", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--torch", action="store_true", help="also time the PyTorch reference train steps")
    parser.add_argument("--bf16", action="store_true",
                        help="also time the bf16 train steps (bf16 matmul inputs, f32 master weights)")
    parser.add_argument("--json", type=Path, default=None, help="write the timings and the run record here")
    args = parser.parse_args(argv)
    # One line naming the first bad value (the old combined line did not say which).
    errors = [resolution_error(r, "--resolution") for r in args.resolution]
    errors += [f"--blocks must be 1..12, got {args.blocks}"] if not 1 <= args.blocks <= 12 else []
    errors = [e for e in errors if e]
    if errors:
        print(f"bench_steps: error: {errors[0]}", file=sys.stderr)
        return EXIT_REFUSED
    if args.json and not args.json.parent.is_dir():
        print(f"bench_steps: error: cannot write {args.json}: no such directory", file=sys.stderr)
        return EXIT_REFUSED
    config = segmenter.SegmenterConfig(vit.ViTConfig(depth=args.blocks), HEAD)
    k1, k2 = jax.random.split(jax.random.key(0))
    params = {"backbone": vit.init(k1, config.backbone), "head": heads.init(k2, config.head)}
    print(f"device {jax.devices()[0].device_kind}, {args.blocks} blocks, batch {args.batch_size}")
    rows = []
    for r in args.resolution:
        rng = np.random.default_rng(0)
        images = jnp.asarray(rng.integers(0, 256, (args.batch_size, r, r, 3), dtype=np.uint8))
        g = r // config.backbone.patch_size
        labels = jnp.asarray(rng.integers(0, HEAD.num_classes, (args.batch_size, g, g)).astype(np.int32))
        times = {p: time_phase(p, config, params, images, labels, args.steps) for p in steps.PHASES}
        ev = jax.jit(lambda p, x: segmenter.log_probs(p, x, config))
        jax.block_until_ready(ev(params, images))
        t0 = time.perf_counter()
        for _ in range(args.steps):
            out = ev(params, images)
        jax.block_until_ready(out)
        fwd = (time.perf_counter() - t0) / args.steps
        print(f"{r}x{r}: head step {times['head'] * 1e3:.1f} ms, finetune step {times['finetune'] * 1e3:.1f} ms, "
              f"forward {fwd * 1e3:.1f} ms")
        patches = args.batch_size * g**2
        phases = {p: {"vitjax_s": t, "vitjax_patches_per_s": patches / t} for p, t in times.items()}
        if args.bf16:
            for phase in steps.PHASES:
                t = time_phase(phase, config, params, images, labels, args.steps, "bfloat16")
                phases[phase] |= {"vitjax_bf16_s": t, "vitjax_bf16_patches_per_s": patches / t}
                print(f"  {phase}: bf16 step {t * 1e3:.1f} ms ({times[phase] / t:.2f}x float32)")
        if args.torch:
            for phase in steps.PHASES:
                t = time_torch(phase, args.blocks, images, labels, args.steps)
                phases[phase] |= {"torch_s": t, "torch_patches_per_s": patches / t, "ratio": t / times[phase]}
                print(f"  {phase}: vitjax {patches / times[phase]:,.0f} patches/s, torch {patches / t:,.0f} patches/s, "
                      f"ratio {t / times[phase]:.2f}")
        rows.append({"resolution": r, "patches": patches, "forward_s": fwd, "phases": phases})
    if args.json:
        report = {"device": jax.devices()[0].device_kind, "blocks": args.blocks, "batch_size": args.batch_size,
                  "steps": args.steps, "rows": rows}
        run_record.write(args.json, report, "train.bench_steps", argv)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
