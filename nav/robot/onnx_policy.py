"""The exported model (convert.flax_to_onnx) driving on ONNX Runtime or OpenVINO, in nav.step's pipeline.

    policy = onnx_policy(Path("runs/sim_240.onnx"), "openvino", task="lane")
    v, omega, out = policy(frame)          # as VitPolicy (nav/robot/policy.py): the same Policy interface

Per frame: the same resize and normalisation as `vitjax.nav.step` (one jitted call, vitjax/image_resize.py's
cv2-exact bilinear resize), the graph on the runtime, then the same controller (`vitjax.controller.steer`, one
jitted call with the same static config), so only the network runs elsewhere. `open_runtime` is also what the
benchmark's ONNX peers run (nav/bench/peers.py): ONNX Runtime's CPU provider with every graph optimisation and
no spinning pool threads, OpenVINO's CPU plugin with the LATENCY hint (f32, or its default precision: bf16
where the CPU has bf16 units).
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import jax
import numpy as np

from convert.onnx_format import INPUT, OnnxModelError, read_metadata
from vitjax import controller, image_resize, preprocess
from vitjax.classes import CLASS_NAMES
from vitjax.resolution import PATCH

RUNTIMES = ("onnxruntime", "openvino", "openvino-f32")
# The packages each runtime imports (the `bench` extra of pyproject.toml pins them).
RUNTIME_PACKAGES = {"onnxruntime": ("onnx", "onnxruntime"), "openvino": ("onnx", "openvino"),
                    "openvino-f32": ("onnx", "openvino")}


def missing_package(runtime: str) -> str | None:
    """The first package `runtime` needs that does not import here, or None."""
    import importlib.util

    return next((m for m in RUNTIME_PACKAGES[runtime] if importlib.util.find_spec(m) is None), None)


def open_runtime(path: Path, runtime: str, threads: int | None = None, outputs=("labels",)):
    """(run, info): run((1, 3, R, R) float32) -> the named outputs' arrays, on `runtime` (RUNTIMES)."""
    threads = threads or os.cpu_count() or 1
    if runtime == "onnxruntime":
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # ORT's pool threads busy-wait for work after each run by default: they would keep spinning while the
        # rest of the frame (and, in a paired benchmark round, the other pipelines) runs.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
        session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        names = list(outputs)
        return (lambda x: session.run(names, {INPUT: x})), {"onnxruntime": ort.__version__}
    if runtime in ("openvino", "openvino-f32"):
        import openvino as ov

        config = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": threads}
        if runtime == "openvino-f32":
            config["INFERENCE_PRECISION_HINT"] = "f32"
        compiled = ov.Core().compile_model(str(path), "CPU", config)
        request = compiled.create_infer_request()
        ports = [compiled.output(name) for name in outputs]

        def run(x):
            request.infer({0: x})
            return [request.get_tensor(p).data for p in ports]

        return run, {"openvino": ov.get_version(),
                     "openvino_precision": compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()}
    raise ValueError(f"unknown runtime {runtime!r}, expected one of {RUNTIMES}")


@functools.partial(jax.jit, static_argnums=1)
def _prepare(frame, r: int):  # (H, W, 3) uint8 -> (1, 3, R, R) float32, as nav.segment_and_steer
    resized = image_resize.resize_linear(frame, (r, r))
    return preprocess.normalize_uint8(resized).transpose(2, 0, 1)[None]


_steer = jax.jit(controller.steer, static_argnums=(2, 3))


class OnnxPolicy:
    """convert.flax_to_onnx's graph + nav.step's resize, normalisation and controller (the Policy interface)."""

    name = "onnx"

    def __init__(self, path: Path, runtime: str, config: controller.ControllerConfig, threads: int | None = None):
        meta = read_metadata(path)
        if tuple(meta["class_names"]) != CLASS_NAMES:
            raise OnnxModelError(f"{path} predicts {meta['class_names']}, not the controller's classes "
                                 f"{list(CLASS_NAMES)}")
        self.resolution, self.backbone, self.config = meta["resolution"], meta["backbone"], config
        self.runtime = runtime
        self._run, self.info = open_runtime(path, runtime, threads)
        self.phi = controller.initial_state(config)

    def reset(self) -> None:
        self.phi = controller.initial_state(self.config)

    def held(self, seconds: float) -> None:
        self.phi = controller.with_elapsed(self.phi, seconds, self.config)

    def __call__(self, frame: np.ndarray):
        x = np.asarray(_prepare(frame, self.resolution))
        (labels,) = self._run(x)
        g = self.resolution // PATCH  # both backbones give one class per 8 x 8 patch
        class_map = np.asarray(labels, np.int32).reshape(g, g)
        self.phi, out = _steer(class_map, self.phi, self.config, frame.shape[1] / frame.shape[0])
        out["class_map"] = class_map
        return float(out["v"]), float(out["omega"]), out


def onnx_policy(path: Path, runtime: str, task: str = "lane", resolution: int | None = None,
                threads: int | None = None, **controller_args) -> OnnxPolicy:
    """An OnnxPolicy; OnnxModelError when the file is not one to drive with or was exported for another R."""
    policy = OnnxPolicy(path, runtime, controller.ControllerConfig(task=task, **controller_args), threads)
    if resolution is not None and resolution != policy.resolution:
        raise OnnxModelError(f"{path} was exported for {policy.resolution}x{policy.resolution}, not --resolution "
                             f"{resolution} (export it again: python -m convert.flax_to_onnx --resolution "
                             f"{resolution})")
    return policy
