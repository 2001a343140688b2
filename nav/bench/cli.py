"""The paper's Table I on this machine: vitjax next to the PyTorch pipeline the authors ran.

    python -m nav.bench --json runs/bench.json                   # ViT 1 and 3 blocks at 240, 480, 960
    python -m nav.bench --reps 7 --bf16 --resolutions 240 480 --json results/bench.json    # the README's Table I
    python -m nav.bench --depths 1 --resolutions 64 --reps 2 --json runs/bench_tiny.json    # CI's tiny mode
    python -m nav.bench --peers --bf16 --reps 7 --resolutions 240 480 --json results/bench.json  # + deployment peers
    python -m nav.bench --depths 1 3 --cnns cnn24 cnn32 --bf16 --reps 5 --resolutions 240 480 --json results/table_i.json
    python -m nav.bench --depths 1 3 --cnns cnn24 cnn32 --bf16 --reps 2 --resolutions 960 --json results/table_i_960.json

Each row runs one worker process per pipeline (vitjax f32, vitjax bf16 with --bf16, PyTorch; same thread
count, random weights of the same network: a ViT cut or, with --cnns, a ResNet-50 cut (nav/bench/models.py),
with the MLP head), so peak RSS is the pipeline's own. Timed: the whole
per-frame pipeline from a raw 480x640 uint8 camera frame to (v, omega):
- vitjax: `vitjax.nav.step` (resize, normalise, ViT, head, argmax, controller in one compiled call);
- PyTorch: cv2.resize + numpy normalise + the reference network forward (convert/torch_reference.py, DINO's
  architecture) + nn.Sequential head + argmax + the controller in numpy (as the authors' agent did).
With --peers (`pip install -e '.[bench]'`): torch.compile, ONNX Runtime and OpenVINO (f32 and default precision)
run the same reference network inside the same per-frame pipeline (nav/bench/peers.py), paired with vitjax in
rounds of their own (vitjax's `peer_rounds` in the JSON).
Timing is paired: each of `--reps` rounds runs a burst of frames (~0.3 s; its mean is the round's time) in
every worker back to back (the others wait idle), then a 2048^2 f32 matmul in each, so a shared or throttled
machine slows both sides of a pair alike. Reported: median and spread of the round times, the median of the
per-round vitjax/PyTorch ratios, compile time, achieved GFLOP/s (analytic FLOPs) and its median share of the
same round's matmul GFLOP/s (bf16: also of a 2048^2 bf16 matmul with f32 accumulation), and each vitjax row's
paired ratio to every other pipeline.
PyTorch's ViT at 960 needs ~21 GB for dense attention; it is skipped unless --torch-960 (the CNNs always run).
The JSON starts with the run record (command, commit, machine, date: cli/run_record.py); results/render.py
turns results/bench.json and results/bench_960.json into the README's Table I.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from nav.bench import models as bench_models
from nav.bench.models import model_flops
from nav.bench.peers import PEERS
from vitjax import backbones, controller, param_tree, preprocess, resnet
from vitjax.classes import CLASS_NAMES
from cli.exit_codes import EXIT_REFUSED
from cli.output_path import check_writable
from vitjax.resolution import PATCH, resolution_error

ROOT = Path(__file__).resolve().parents[1]
# Every pipeline runs the project's controller: the deployed lane controller (the PyTorch side re-does it in numpy).
# The networks (the four backbones with the authors' MLP head) are in nav/bench/models.py.
CONTROL = controller.ControllerConfig(task="lane")
VITJAX = ("vitjax", "vitjax-bf16")
FRAMEWORKS = (*VITJAX, "torch", *PEERS)
# Rough peak of the PyTorch reference at 960 (not measured): its dense (6, 14401, 14401) f32 attention is ~5 GB
# per matrix, and about four are alive at once (scores, scaled scores, softmax, the previous block's attention).
TORCH_960_GB = 21


def _stats(times):
    t = np.asarray(times)
    return {"median_s": float(np.median(t)), "min_s": float(t.min()), "max_s": float(t.max()),
            "images_per_s": float(1.0 / np.median(t)), "times_s": [float(x) for x in t]}


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _frame():
    from nav.show_attention import read_frame

    import cv2

    rgb = read_frame(ROOT / "nav" / "assets" / "duckietown_frame.jpg")
    return cv2.resize(rgb, (640, 480), interpolation=cv2.INTER_LINEAR)


def pipeline_vitjax(model_token, r: int, compute_dtype: str | None = None):
    """(run one frame, run one 2048^2 f32 matmul, info): `vitjax.nav.step` on the bundled frame."""
    import jax

    from vitjax import nav, segmenter

    cfg = bench_models.segmenter_config(model_token)
    key = jax.random.key(0)
    params = segmenter.init(key, cfg)
    model = segmenter.Segmenter(params, cfg, CLASS_NAMES, r, {})
    pilot = nav.pilot(model, task=CONTROL.task, resolution=r, compute_dtype=compute_dtype)
    frame, phi = jax.device_put(_frame()), nav.initial_state()
    a = jax.random.normal(key, (2048, 2048))
    mm = jax.jit(lambda a: a @ a)
    mm(a).block_until_ready()
    # The bf16 pipeline's ceiling: bf16 inputs, f32 accumulation, as its matmuls run (vitjax/matmul.py).
    a16 = a.astype(jax.numpy.bfloat16)
    mm16 = jax.jit(lambda a: jax.numpy.matmul(a, a, preferred_element_type=jax.numpy.float32))
    mm16(a16).block_until_ready()

    def memory():
        stats = jax.devices()[0].memory_stats() or {}
        return {"device_peak_mb": stats["peak_bytes_in_use"] / 2**20} if "peak_bytes_in_use" in stats else {}

    trained = {k: v for k, v in params.items() if k != backbones.STATS}  # running statistics are not parameters
    info = {"device": str(jax.devices()[0]), "params": param_tree.param_count(trained), "jax": jax.__version__}
    run = lambda: jax.block_until_ready(nav.step(pilot, frame, phi))
    return run, lambda: mm(a).block_until_ready(), info, memory, lambda: mm16(a16).block_until_ready()


def numpy_controller(gh: int, gw: int, config: controller.ControllerConfig = CONTROL):
    """The deployed agent's proportional controller in numpy, as the authors' pipeline ran it after torch:
    (gh, gw) int class map -> omega (rad/s). Class weights, region of interest, halves and limits all come
    from `config` and `controller.region_coverage`, so it computes `vitjax.controller.steer`'s omega
    (tests/test_bench.py checks both signs, saturation and ignored patches)."""
    if config.form != "proportional":
        raise ValueError(f"the numpy controller is the proportional form, got {config.form!r}")
    rows, left_cols, right_cols = controller.region_coverage(gh, gw, config)
    left_cover, right_cover = rows * left_cols, rows * right_cols  # (gh, gw) each
    w_left = np.asarray(config.class_weights("left"), np.float32)
    w_right = np.asarray(config.class_weights("right"), np.float32)
    per_cell = (config.display / gh) * (config.display / gw) * config.cell_weight  # display pixels x weight

    def omega(labels) -> float:
        ids, valid = np.clip(labels, 0, len(w_left) - 1), labels >= 0  # -1 (ignore) weighs nothing
        left = np.sum(np.where(valid, w_left[ids], 0.0) * left_cover) * per_cell
        right = np.sum(np.where(valid, w_right[ids], 0.0) * right_cover) * per_cell
        steer = right - left
        return float(np.sign(steer) * min(abs(steer), config.steer_max) / config.steer_max * config.omega_max)

    return omega


def pipeline_torch(model, r: int):
    """The authors' per-frame pipeline: cv2 resize, numpy normalise, the torch network + head, numpy controller."""
    import cv2
    import torch

    backbone, head = bench_models.torch_network(model)
    mean, std = preprocess.IMAGENET_MEAN, preprocess.IMAGENET_STD
    frame = _frame()
    g = r // PATCH
    control = numpy_controller(g, g)

    def run():
        x = cv2.resize(frame, (r, r), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
        x = torch.from_numpy(((x - mean) / std).transpose(2, 0, 1)[None].copy())
        with torch.no_grad():
            feats = bench_models.torch_patch_features(model, backbone, x)  # (N, D)
            labels = head(feats).argmax(-1).numpy().reshape(g, g)
        return control(labels)

    a = torch.randn(2048, 2048)
    return run, lambda: a @ a, {"threads": torch.get_num_threads(), "torch": torch.__version__}, dict


def serve(framework: str, model, r: int) -> int:
    """Worker process: set up and warm up, then answer one stdin command per line with one JSON line:
    `frame` -> mean seconds per pipeline call over one burst, `matmul` -> GFLOP/s of one 2048^2 f32 matmul,
    `matmul_bf16` (vitjax workers) -> the same in bf16 with f32 accumulation, `end` -> peak memory."""
    if framework not in FRAMEWORKS:
        print(f"bench worker: unknown framework {framework!r}, expected one of {FRAMEWORKS}", file=sys.stderr)
        return EXIT_REFUSED
    t0 = time.perf_counter()
    matmul_bf16 = None
    if framework == "torch":
        run, matmul, info, memory = pipeline_torch(model, r)
    elif framework in PEERS:
        from nav.bench.peers import missing_package, pipeline_peer

        if missing := missing_package(framework):
            print(f"bench worker: {framework} needs the package {missing!r}: pip install -e '.[bench]'",
                  file=sys.stderr)
            return EXIT_REFUSED

        g = r // 8
        run, matmul, info = pipeline_peer(framework, model, r, _frame(), numpy_controller(g, g),
                                          preprocess.IMAGENET_MEAN, preprocess.IMAGENET_STD)
        memory = dict
    else:
        run, matmul, info, memory, matmul_bf16 = pipeline_vitjax(
            model, r, "bfloat16" if framework == "vitjax-bf16" else None)
    t1 = time.perf_counter()
    run()  # compiles (vitjax) / warms up (torch)
    t2 = time.perf_counter()
    run()
    # A round runs a burst of frames (about 0.3 s) so that one frame's cold start after the other workers' turn
    # (caches, sleeping threads) does not dominate small inputs; the reported time is the burst's mean.
    burst = int(min(20, max(1, round(0.3 / (time.perf_counter() - t2)))))
    first = "compile_s" if framework in (*VITJAX, "torch-compile") else "warmup_s"
    print(json.dumps(info | {"setup_s": t1 - t0, first: t2 - t1, "burst": burst}), flush=True)
    for line in sys.stdin:
        cmd = line.strip()
        t0 = time.perf_counter()
        if cmd == "frame":
            for _ in range(burst):
                run()
            print(json.dumps({"s": (time.perf_counter() - t0) / burst}), flush=True)
        elif cmd == "matmul" or (cmd == "matmul_bf16" and matmul_bf16):
            (matmul if cmd == "matmul" else matmul_bf16)()
            print(json.dumps({"gflops": 2 * 2048**3 / (time.perf_counter() - t0) / 1e9}), flush=True)
        elif cmd == "end":
            print(json.dumps({"peak_rss_mb": _peak_rss_mb()} | memory()), flush=True)
            return 0
    return 1


class Worker:
    """One framework's pipeline in its own process (its own peak RSS), driven one repetition at a time."""

    def __init__(self, framework: str, model, r: int):
        cmd = [sys.executable, "-m", "nav.bench", "--worker", framework, str(model), str(r)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, cwd=ROOT)
        self.info = self._read()

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait()
            tail = (self.proc.stderr.read().strip().splitlines() or ["no output"])[-1]
            raise RuntimeError(f"exit {self.proc.returncode}: {tail[:200]}")
        return json.loads(line)

    def ask(self, cmd: str) -> dict:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


def measure_row(model, r: int, reps: int, frameworks: list[str]) -> dict:
    """Paired timing: every repetition times each framework back to back (workers wait idle in between), so
    the ratio of each pair sees the same machine conditions; the 2048^2 matmul is timed in each round too."""
    out, workers = {}, {}
    try:
        for fw in frameworks:
            try:
                workers[fw] = Worker(fw, model, r)
            except RuntimeError as e:
                out[fw] = {"error": str(e)}
        times = {fw: [] for fw in workers}
        gflops = {fw: [] for fw in workers}
        gflops_bf16 = {fw: [] for fw in workers}
        for _ in range(reps):
            for fw, w in list(workers.items()):
                try:
                    times[fw].append(w.ask("frame")["s"])
                    gflops[fw].append(w.ask("matmul")["gflops"])
                    if fw == "vitjax-bf16":
                        gflops_bf16[fw].append(w.ask("matmul_bf16")["gflops"])
                except RuntimeError as e:
                    out[fw] = {"error": str(e)}
                    w.close()
                    del workers[fw]
        flops = model_flops(model, r)
        for fw, w in workers.items():
            res = w.info | _stats(times[fw]) | w.ask("end")
            per_round = [flops / t / 1e9 for t in times[fw]]
            res["gflops"] = float(np.median(per_round))
            res["matmul_gflops"] = float(np.median(gflops[fw]))
            res["share_of_matmul"] = float(np.median([a / b for a, b in zip(per_round, gflops[fw])]))
            if gflops_bf16[fw]:
                res["matmul_bf16_gflops"] = float(np.median(gflops_bf16[fw]))
                res["share_of_bf16_matmul"] = float(np.median([a / b for a, b in zip(per_round, gflops_bf16[fw])]))
            out[fw] = res
        for fw in VITJAX:
            if fw not in workers:
                continue
            # ratios[other] = the other pipeline's time / this one's, paired round by round (> 1: vitjax faster)
            for other in (o for o in workers if o not in VITJAX):
                pairs = [t / j for j, t in zip(times[fw], times[other])]
                out[fw].setdefault("ratios", {})[other] = {
                    "median": float(np.median(pairs)), "range": [float(min(pairs)), float(max(pairs))],
                    "paired": pairs}
            if "torch" in workers:  # the eager PyTorch pipeline, Table I's first comparison
                pairs = out[fw]["ratios"]["torch"]
                out[fw]["paired_ratios"], out[fw]["ratio"], out[fw]["ratio_range"] = (
                    pairs["paired"], pairs["median"], pairs["range"])
    finally:
        for w in workers.values():
            w.close()
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nav.bench", description=__doc__.split("\n")[0])
    parser.add_argument("--depths", type=int, nargs="*", default=[1, 3], help="ViT rows (none: --depths alone)")
    parser.add_argument("--cnns", nargs="*", choices=resnet.ARCHS, default=[],
                        help="also the paper's CNN rows: the DINO ResNet-50 cuts (cnn24, cnn32)")
    parser.add_argument("--resolutions", type=int, nargs="+", default=[240, 480, 960])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--no-torch", action="store_true", help="vitjax rows only")
    parser.add_argument("--torch-960", action="store_true", help="also run PyTorch at 960 (~21 GB)")
    parser.add_argument("--bf16", action="store_true", help="also time vitjax with bf16 matmuls (f32 accumulation)")
    parser.add_argument("--peers", action="store_true",
                        help="also time torch.compile, ONNX Runtime and OpenVINO (pip install -e '.[bench]')")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--worker", nargs=3, metavar=("FRAMEWORK", "DEPTH", "R"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        return serve(args.worker[0], bench_models.parse(args.worker[1]), int(args.worker[2]))
    # One line naming the first bad value (the old combined line did not say which flag was wrong).
    errors = [resolution_error(r, "--resolutions") for r in args.resolutions]
    if "cnn32" in args.cnns:  # its layer3 runs at stride 16
        errors += [resolution_error(r, "--resolutions (with cnn32)", 16) for r in args.resolutions]
    errors += [f"--depths must be 1..12, got {d}" for d in args.depths if not 1 <= d <= 12]
    errors += [f"--reps must be >= 1, got {args.reps}"] if args.reps < 1 else []
    if args.json:
        try:
            check_writable(args.json, "--json")  # before minutes of timing, not after
        except ValueError as e:
            errors.append(str(e))
    errors = [e for e in errors if e]
    if errors:
        print(f"bench: error: {errors[0]}", file=sys.stderr)
        return EXIT_REFUSED
    rows = []
    print(f"{'model':12s} {'R':>4s} {'patches':>7s} {'params':>10s} {'vitjax im/s':>11s} {'torch im/s':>10s} "
          f"{'ratio':>5s} {'bf16 im/s':>9s} {'ratio':>5s} {'jax MB':>6s} {'torch MB':>8s} {'GFLOP/s':>7s} "
          f"{'matmul':>6s} {'share':>5s}")
    fmt = lambda d, k, f: format(d[k], f) if k in d else "-"
    for model in [*args.depths, *args.cnns]:
        for r in args.resolutions:
            frameworks = ["vitjax"] + (["vitjax-bf16"] if args.bf16 else [])
            peers = []
            if not args.no_torch and (r < 960 or args.torch_960 or not bench_models.is_vit(model)):
                frameworks.append("torch")
                peers = list(PEERS) if args.peers else []
            key = {"depth": model} if bench_models.is_vit(model) else {"arch": model}
            row = {"model": bench_models.label(model), **key, "resolution": r, "output": r // 8,
                   "patches": (r // 8) ** 2, "gflop_per_frame": model_flops(model, r) / 1e9}
            row |= measure_row(model, r, args.reps, frameworks)
            if peers:
                # The peers are paired with vitjax in rounds of their own: with all seven pipelines in one round,
                # eager PyTorch at 480 ran at half its speed (1.06 against 2.35 im/s with vitjax alone or with
                # the peers alone), a disturbance between processes this benchmark cannot remove.
                vit_fws = [fw for fw in frameworks if fw in VITJAX]
                second = measure_row(model, r, args.reps, vit_fws + peers)
                for fw in vit_fws:
                    keep = ("images_per_s", "median_s", "times_s", "ratios")
                    row[fw]["peer_rounds"] = {k: second[fw][k] for k in keep if k in second[fw]}
                    row[fw].setdefault("ratios", {}).update(second[fw].get("ratios", {}))
                row |= {p: second[p] for p in peers}
                frameworks += peers
            if not args.no_torch and "torch" not in frameworks:
                row["torch"] = {"skipped": "dense attention; --torch-960 runs it", "estimated_peak_gb": TORCH_960_GB}
            j, b, t = row["vitjax"], row.get("vitjax-bf16", {}), row.get("torch", {})
            if "ratio" in j:
                row["ratio"] = j["ratio"]
            rows.append(row)
            print(f"{row['model']:12s} {r:4d} {row['patches']:7d} {fmt(j, 'params', ',d'):>10s} "
                  f"{fmt(j, 'images_per_s', '.2f'):>11s} {fmt(t, 'images_per_s', '.2f'):>10s} "
                  f"{fmt(j, 'ratio', '.2f'):>5s} {fmt(b, 'images_per_s', '.2f'):>9s} {fmt(b, 'ratio', '.2f'):>5s} "
                  f"{fmt(j, 'peak_rss_mb', '.0f'):>6s} {fmt(t, 'peak_rss_mb', '.0f'):>8s} {fmt(j, 'gflops', '.1f'):>7s} "
                  f"{fmt(j, 'matmul_gflops', '.1f'):>6s} {fmt(j, 'share_of_matmul', '.0%'):>5s}", flush=True)
            for fw in frameworks:
                if "error" in row.get(fw, {}):
                    print(f"  {fw}: {row[fw]['error']}", flush=True)
                elif fw in PEERS and fw in row:
                    vs = "  ".join(f"{v}/{fw} {row[v]['ratios'][fw]['median']:.2f}" for v in VITJAX
                                   if fw in row.get(v, {}).get("ratios", {}))
                    print(f"  {fw:13s} {row[fw]['images_per_s']:8.2f} im/s  {vs}", flush=True)
    if args.json:
        from cli import run_record

        run_record.write(args.json, {"reps": args.reps, "rows": rows}, "nav.bench", argv)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
