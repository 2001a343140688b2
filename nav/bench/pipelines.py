"""nav.bench's pipelines and their timing (the library behind `python -m nav.bench`, nav/bench/cli.py).

    pipe = pipeline_vitjax(1, 240)        # a Pipeline: pipe.run() times one frame through vitjax.nav.step
    row = measure_row(1, 240, reps=5, frameworks=["vitjax", "torch"])    # paired rounds, one worker process each

Every pipeline times a raw 480x640 uint8 camera frame (`frame()`, the bundled nav/assets/duckietown_frame.jpg) to
(v, omega) under the project's lane controller (CONTROL): vitjax's `nav.step` in one compiled call, or the authors'
PyTorch pipeline (cv2 resize, numpy normalise, the reference network and head, `numpy_controller`), or a deployment
peer (nav/bench/peers.py). `serve` is a worker process's loop (`python -m nav.bench --worker FRAMEWORK MODEL R`),
`Worker` drives one from the parent, `measure_row` pairs them round by round (nav/bench/cli.py's docstring has the
method).
"""

from __future__ import annotations

import dataclasses
import json
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from nav.bench import models as bench_models
from nav.bench.models import model_flops
from nav.bench.peers import PEERS, missing_package, runner
from nav.robot.frame_sources import read_frame
from vitjax import backbones, controller, param_tree, preprocess
from vitjax.classes import CLASS_NAMES
from cli.exit_codes import EXIT_REFUSED
from vitjax.resolution import PATCH

ROOT = Path(__file__).resolve().parents[2]
FRAME_FILE = ROOT / "nav" / "assets" / "duckietown_frame.jpg"
# Every pipeline runs the project's controller: the deployed lane controller (the PyTorch side re-does it in numpy).
# The networks (the four backbones with the authors' MLP head) are in nav/bench/models.py.
CONTROL = controller.ControllerConfig(task="lane")
# f32, bf16 matmuls, f32 with the fused attention kernel, and what `auto` picks (vitjax/fastest.py, timed in the
# worker before its rounds)
VITJAX = ("vitjax", "vitjax-bf16", "vitjax-ffi", "vitjax-auto")
# nav.run --runtime R: an ONNX runtime inside vitjax's per-frame pipeline (nav/robot/onnx_policy.py), one per peer
NAVRUN = {"navrun-onnxruntime": "onnxruntime", "navrun-openvino": "openvino", "navrun-openvino-f32": "openvino-f32"}
FRAMEWORKS = (*VITJAX, "torch", *PEERS, *NAVRUN)


@dataclasses.dataclass(frozen=True)
class Pipeline:
    """One framework's per-frame pipeline, set up in a worker: `run()` takes the frame to (v, omega), `matmul()`
    runs one 2048^2 f32 matmul in the same framework, `info` (device, parameter count, versions) goes into the
    JSON; `memory()` says the device's peak and `matmul_bf16()` (vitjax) runs the bf16 matmul with f32
    accumulation, where the framework has them."""

    run: Callable[[], object]
    matmul: Callable[[], object]
    info: dict
    memory: Callable[[], dict] = dict
    matmul_bf16: Callable[[], object] | None = None


def _stats(times):
    t = np.asarray(times)
    return {"median_s": float(np.median(t)), "min_s": float(t.min()), "max_s": float(t.max()),
            "images_per_s": float(1.0 / np.median(t)), "times_s": [float(x) for x in t]}


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def frame():
    """The bundled Duckietown camera frame (nav/assets/duckietown_frame.jpg) as a raw 480x640 uint8 RGB frame."""
    import cv2

    rgb = read_frame(FRAME_FILE)
    return cv2.resize(rgb, (640, 480), interpolation=cv2.INTER_LINEAR)


def pipeline_vitjax(model_token, r: int, compute_dtype: str | None = None, attention: str = "jax") -> Pipeline:
    """`vitjax.nav.step` on the bundled frame (random weights of seed 0), with its device memory and both matmuls;
    attention="ffi": the fused C++ attention kernel (its build status goes into `info`); compute_dtype and
    attention "auto": what vitjax.fastest picks here (its choice goes into `info`)."""
    import jax

    from vitjax import fastest, host_memory, nav, segmenter
    from vitjax.kernels import attention_ffi

    cfg = bench_models.segmenter_config(model_token)
    key = jax.random.key(0)
    params = segmenter.init(key, cfg)
    model = segmenter.Segmenter(params, cfg, CLASS_NAMES, r, {})
    auto = {}
    if compute_dtype == "auto":
        choice = fastest.resolve(model, r, "auto", "auto")
        compute_dtype, attention = choice["compute_dtype"], choice["attention"]
        auto = {"auto": {k: choice[k] for k in ("winner", "chosen_by", "ms")}}
    pilot = nav.pilot(model, task=CONTROL.task, resolution=r, compute_dtype=compute_dtype, attention=attention)
    camera, phi = jax.device_put(frame()), nav.initial_state()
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
    info = {"device": str(jax.devices()[0]), "params": param_tree.param_count(trained), "jax": jax.__version__,
            "attention": attention_ffi.status() if attention == "ffi" else "jax", "host_memory": host_memory.status(),
            **auto}
    return Pipeline(run=lambda: jax.block_until_ready(nav.step(pilot, camera, phi)),
                    matmul=lambda: mm(a).block_until_ready(), info=info, memory=memory,
                    matmul_bf16=lambda: mm16(a16).block_until_ready())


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


def pipeline_torch(model, r: int) -> Pipeline:
    """The authors' per-frame pipeline: cv2 resize, numpy normalise, the torch network + head, numpy controller."""
    import cv2
    import torch

    backbone, head = bench_models.torch_network(model)
    mean, std = preprocess.IMAGENET_MEAN, preprocess.IMAGENET_STD
    camera = frame()
    g = r // PATCH
    control = numpy_controller(g, g)

    def run():
        x = cv2.resize(camera, (r, r), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
        x = torch.from_numpy(((x - mean) / std).transpose(2, 0, 1)[None].copy())
        with torch.no_grad():
            feats = bench_models.torch_patch_features(model, backbone, x)  # (N, D)
            labels = head(feats).argmax(-1).numpy().reshape(g, g)
        return control(labels)

    a = torch.randn(2048, 2048)
    return Pipeline(run=run, matmul=lambda: a @ a, info={"threads": torch.get_num_threads(), "torch": torch.__version__})


def pipeline_peer(peer: str, model, r: int) -> Pipeline:
    """The PyTorch row's per-frame pipeline with the network run by `peer` (nav/bench/peers.py's runner)."""
    import cv2
    import torch

    camera, mean, std = frame(), preprocess.IMAGENET_MEAN, preprocess.IMAGENET_STD
    g = r // PATCH
    control = numpy_controller(g, g)
    net, info = runner(peer, model, r, torch.get_num_threads())

    def run():
        x = cv2.resize(camera, (r, r), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
        x = np.ascontiguousarray(((x - mean) / std).transpose(2, 0, 1)[None])  # (1, 3, R, R)
        return control(np.asarray(net(x)).reshape(g, g))

    a = torch.randn(2048, 2048)
    return Pipeline(run=run, matmul=lambda: a @ a, info=info | {"threads": torch.get_num_threads()})


def pipeline_navrun(runtime: str, model, r: int) -> Pipeline:
    """`nav.run --runtime RUNTIME`'s per-frame pipeline (nav/robot/onnx_policy.py: vitjax's jitted resize and
    normalisation, the graph on the runtime, vitjax's jitted controller) on convert.flax_to_onnx's export of the
    vitjax model of seed 0: the same graph the peer runs, with its metadata."""
    import tempfile

    import jax
    import torch

    from convert import onnx_export
    from nav.robot.onnx_policy import onnx_policy
    from vitjax import segmenter

    cfg = bench_models.segmenter_config(model)
    tmp = tempfile.TemporaryDirectory(prefix="vitjax_navrun_")
    path = Path(tmp.name) / "model.onnx"
    onnx_export.write(segmenter.Segmenter(segmenter.init(jax.random.key(0), cfg), cfg, CLASS_NAMES, r, {}), r, path)
    policy = onnx_policy(path, runtime, task=CONTROL.task, threads=torch.get_num_threads())
    camera = frame()
    a = torch.randn(2048, 2048)

    def run():
        return policy(camera)[:2]

    run.tmp = tmp  # the file lives as long as the pipeline (OpenVINO may map it)

    return Pipeline(run=run, matmul=lambda: a @ a, info=policy.info | {"threads": torch.get_num_threads()})


def build(framework: str, model, r: int) -> Pipeline:
    """The pipeline a worker for `framework` (one of FRAMEWORKS) times."""
    if framework in NAVRUN:
        return pipeline_navrun(NAVRUN[framework], model, r)
    if framework == "torch":
        return pipeline_torch(model, r)
    if framework in PEERS:
        return pipeline_peer(framework, model, r)
    dtype, attention = {"vitjax-bf16": ("bfloat16", "jax"), "vitjax-ffi": (None, "ffi"),
                        "vitjax-auto": ("auto", "auto")}.get(framework, (None, "jax"))
    return pipeline_vitjax(model, r, dtype, attention)


def serve(framework: str, model, r: int) -> int:
    """Worker process: set up and warm up, then answer one stdin command per line with one JSON line:
    `frame` -> mean seconds per pipeline call over one burst, `matmul` -> GFLOP/s of one 2048^2 f32 matmul,
    `matmul_bf16` (vitjax workers) -> the same in bf16 with f32 accumulation, `end` -> peak memory."""
    if framework not in FRAMEWORKS:
        print(f"bench worker: unknown framework {framework!r}, expected one of {FRAMEWORKS}", file=sys.stderr)
        return EXIT_REFUSED
    if framework in (*PEERS, *NAVRUN) and (missing := missing_package(NAVRUN.get(framework, framework))):
        print(f"bench worker: {framework} needs the package {missing!r}: pip install -e '.[bench]'",
              file=sys.stderr)
        return EXIT_REFUSED
    t0 = time.perf_counter()
    pipe = build(framework, model, r)
    t1 = time.perf_counter()
    pipe.run()  # compiles (vitjax) / warms up (torch)
    t2 = time.perf_counter()
    pipe.run()
    # A round runs a burst of frames (about 0.3 s) so that one frame's cold start after the other workers' turn
    # (caches, sleeping threads) does not dominate small inputs; the reported time is the burst's mean.
    burst = int(min(20, max(1, round(0.3 / (time.perf_counter() - t2)))))
    first = "compile_s" if framework in (*VITJAX, "torch-compile") else "warmup_s"
    print(json.dumps(pipe.info | {"setup_s": t1 - t0, first: t2 - t1, "burst": burst}), flush=True)
    for line in sys.stdin:
        cmd = line.strip()
        if (reply := _answer(pipe, cmd, burst)) is not None:
            print(json.dumps(reply), flush=True)
        if cmd == "end":
            return 0
    return 1


def _answer(pipe: Pipeline, cmd: str, burst: int) -> dict | None:
    """One worker command's reply (None: not a command this worker knows)."""
    t0 = time.perf_counter()
    if cmd == "frame":
        for _ in range(burst):
            pipe.run()
        return {"s": (time.perf_counter() - t0) / burst}
    if cmd == "matmul" or (cmd == "matmul_bf16" and pipe.matmul_bf16):
        (pipe.matmul if cmd == "matmul" else pipe.matmul_bf16)()
        return {"gflops": 2 * 2048**3 / (time.perf_counter() - t0) / 1e9}
    if cmd == "end":
        return {"peak_rss_mb": _peak_rss_mb()} | pipe.memory()
    return None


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
