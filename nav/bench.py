"""The paper's Table I on this machine: vitjax next to the PyTorch pipeline the authors ran.

    python -m nav.bench --json runs/bench.json                   # ViT 1 and 3 blocks at 240, 480, 960
    python -m nav.bench --depths 1 --resolutions 240 --reps 1 --json runs/bench_tiny.json   # CI's tiny mode

Each row runs in fresh processes (one for vitjax, one for PyTorch; same thread count, same weights: random
DINO-initialised ViT + MLP head), so peak RSS is the row's own. Timed: the whole per-frame pipeline from a raw
480x640 uint8 camera frame to (v, omega):
- vitjax: `vitjax.nav.step` (resize, normalise, ViT, head, argmax, controller in one compiled call);
- PyTorch: cv2.resize + numpy normalise + the reference ViT forward (tests/torch_dino_reference.py, DINO's
  architecture) + nn.Sequential head + argmax + the controller in numpy (as the authors' agent did).
Median and spread of `--reps` timed repetitions after one warm-up; compile time separately; achieved GFLOP/s
(analytic FLOPs of the model) next to this machine's f32 matmul GFLOP/s measured in the same run.
PyTorch at 960 needs ~21 GB for dense attention; it is skipped unless --torch-960.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HEAD_WIDTHS = (384, 200, 100, 7)


def model_flops(depth: int, r: int) -> float:
    """Multiply-adds x 2 of one forward (ViT + MLP head) at R x R."""
    n = 1 + (r // 8) ** 2
    d, m = 384, 1536
    per_block = 2 * n * d * 3 * d + 2 * 2 * n * n * d + 2 * n * d * d + 2 * 2 * n * d * m
    head = 2 * (n - 1) * sum(a * b for a, b in zip(HEAD_WIDTHS[:-1], HEAD_WIDTHS[1:]))
    return 2 * (n - 1) * 192 * d + depth * per_block + head


def _stats(times):
    t = np.asarray(times)
    return {"median_s": float(np.median(t)), "min_s": float(t.min()), "max_s": float(t.max()),
            "images_per_s": float(1.0 / np.median(t))}


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _frame():
    from nav.show_attention import read_frame

    import cv2

    rgb = read_frame(ROOT / "nav" / "assets" / "duckietown_frame.jpg")
    return cv2.resize(rgb, (640, 480), interpolation=cv2.INTER_LINEAR)


def row_vitjax(depth: int, r: int, reps: int, compute_dtype: str | None = None) -> dict:
    import jax

    from vitjax import heads, nav, segmenter, vit

    cfg = segmenter.SegmenterConfig(vit.ViTConfig(depth=depth), heads.HeadConfig("mlp", 7))
    key = jax.random.key(0)
    params = {"backbone": vit.init(key, cfg.vit), "head": heads.init(jax.random.fold_in(key, 1), cfg.head)}
    model = segmenter.Segmenter(params, cfg, tuple(range(7)), r, {})
    pilot = nav.pilot(model, task="lane", resolution=r, compute_dtype=compute_dtype)
    frame, phi = jax.device_put(_frame()), nav.initial_state()
    t0 = time.perf_counter()
    jax.block_until_ready(nav.step(pilot, frame, phi))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(nav.step(pilot, frame, phi))
        times.append(time.perf_counter() - t0)
    a = jax.random.normal(key, (2048, 2048))
    mm = jax.jit(lambda a: a @ a)
    mm(a).block_until_ready()
    t0 = time.perf_counter()
    for _ in range(5):
        mm(a).block_until_ready()
    matmul_gflops = 5 * 2 * 2048**3 / (time.perf_counter() - t0) / 1e9
    out = _stats(times) | {"compile_s": compile_s, "peak_rss_mb": _peak_rss_mb(), "matmul_gflops": matmul_gflops,
                           "device": str(jax.devices()[0]), "params": vit.param_count(params)}
    out["gflops"] = model_flops(depth, r) / out["median_s"] / 1e9
    return out


def row_torch(depth: int, r: int, reps: int) -> dict:
    import cv2
    import torch

    sys.path.insert(0, str(ROOT / "tests"))
    from torch_dino_reference import VisionTransformer

    torch.manual_seed(0)
    backbone = VisionTransformer(depth=depth).eval()
    w = HEAD_WIDTHS
    head = torch.nn.Sequential(torch.nn.Linear(w[0], w[1]), torch.nn.ReLU(), torch.nn.Linear(w[1], w[2]),
                               torch.nn.ReLU(), torch.nn.Linear(w[2], w[3]), torch.nn.LogSoftmax(-1)).eval()
    mean, std = np.array([0.485, 0.456, 0.406], np.float32), np.array([0.229, 0.224, 0.225], np.float32)
    frame = _frame()
    g = r // 8
    roi = np.zeros((g, g), bool)
    roi[int(round(5 / 8 * g)):] = True

    def pipeline():
        x = cv2.resize(frame, (r, r), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
        x = torch.from_numpy(((x - mean) / std).transpose(2, 0, 1)[None].copy())
        with torch.no_grad():
            tokens, _ = backbone(x)
            labels = head(tokens[0, 1:]).argmax(-1).numpy().reshape(g, g)
        left = np.sum((labels[:, : g // 2] == 1) & roi[:, : g // 2]) * 3.0  # the agent's numpy controller
        right = np.sum((labels[:, g // 2 :] == 2) & roi[:, g // 2 :]) * 1.5
        steer = (right - left) * (480 / g) ** 2 * 0.01
        return np.sign(steer) * min(abs(steer), 300) / 300 * 6.0

    t0 = time.perf_counter()
    pipeline()
    warm_s = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        pipeline()
        times.append(time.perf_counter() - t0)
    out = _stats(times) | {"warmup_s": warm_s, "peak_rss_mb": _peak_rss_mb(), "threads": torch.get_num_threads()}
    out["gflops"] = model_flops(depth, r) / out["median_s"] / 1e9
    return out


def _run_row(framework, depth, r, reps):
    cmd = [sys.executable, "-m", "nav.bench", "--row", framework, str(depth), str(r), "--reps", str(reps)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": f"exit {proc.returncode}: {tail[:200]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nav.bench", description=__doc__.split("\n")[0])
    parser.add_argument("--depths", type=int, nargs="+", default=[1, 3])
    parser.add_argument("--resolutions", type=int, nargs="+", default=[240, 480, 960])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--no-torch", action="store_true", help="vitjax rows only")
    parser.add_argument("--torch-960", action="store_true", help="also run PyTorch at 960 (~21 GB)")
    parser.add_argument("--bf16", action="store_true", help="also time vitjax with bf16 matmuls (f32 accumulation)")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--row", nargs=3, metavar=("FRAMEWORK", "DEPTH", "R"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.row:
        fw, depth, r = args.row[0], int(args.row[1]), int(args.row[2])
        if fw == "torch":
            print(json.dumps(row_torch(depth, r, args.reps)))
        else:
            print(json.dumps(row_vitjax(depth, r, args.reps, "bfloat16" if fw == "vitjax-bf16" else None)))
        return 0
    bad = [r for r in args.resolutions if r <= 0 or r % 8] + [d for d in args.depths if not 1 <= d <= 12]
    if bad or args.reps < 1:
        print(f"bench: error: resolutions must be multiples of 8, depths 1..12, reps >= 1 (got {bad or args.reps})",
              file=sys.stderr)
        return 2
    rows = []
    print(f"{'model':9s} {'R':>4s} {'patches':>7s} {'params':>10s} {'vitjax im/s':>12s} {'torch im/s':>11s} "
          f"{'ratio':>6s} {'jax RSS MB':>10s} {'torch RSS MB':>12s} {'GFLOP/s':>8s} {'matmul':>7s} {'bf16 im/s':>9s}")
    for depth in args.depths:
        for r in args.resolutions:
            row = {"model": f"ViT {depth} block{'s' if depth > 1 else ''}", "depth": depth, "resolution": r,
                   "output": r // 8, "patches": (r // 8) ** 2, "vitjax": _run_row("vitjax", depth, r, args.reps)}
            if args.bf16:
                row["vitjax-bf16"] = _run_row("vitjax-bf16", depth, r, args.reps)
            if not args.no_torch and (r < 960 or args.torch_960):
                row["torch"] = _run_row("torch", depth, r, args.reps)
            j, t = row["vitjax"], row.get("torch", {})
            if "images_per_s" in j and "images_per_s" in t:
                row["ratio"] = j["images_per_s"] / t["images_per_s"]
            rows.append(row)
            fmt = lambda d, k, f: format(d[k], f) if k in d else "-"
            print(f"{row['model']:9s} {r:4d} {row['patches']:7d} {fmt(j, 'params', ',d'):>10s} "
                  f"{fmt(j, 'images_per_s', '.2f'):>12s} {fmt(t, 'images_per_s', '.2f'):>11s} "
                  f"{fmt(row, 'ratio', '.2f'):>6s} {fmt(j, 'peak_rss_mb', '.0f'):>10s} "
                  f"{fmt(t, 'peak_rss_mb', '.0f'):>12s} {fmt(j, 'gflops', '.1f'):>8s} {fmt(j, 'matmul_gflops', '.1f'):>7s} "
                  f"{fmt(row.get('vitjax-bf16', {}), 'images_per_s', '.2f'):>9s}",
                  flush=True)
            for fw in ("vitjax", "vitjax-bf16", "torch"):
                if "error" in row.get(fw, {}):
                    print(f"  {fw}: {row[fw]['error']}", flush=True)
    report = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                          "cpus": os.cpu_count()}, "reps": args.reps, "rows": rows}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
