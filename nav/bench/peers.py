"""What a deployer would run instead of vitjax, as nav.bench workers: torch.compile of the reference pipeline, and
an ONNX export of the same reference model run by ONNX Runtime and by OpenVINO (f32 and its default precision).

    python -m nav.bench --peers --bf16 --reps 7 --resolutions 240 480 --json results/bench.json   # with every peer
    .venv/bin/pip install -e '.[bench]'      # the peers' packages (onnx, onnxruntime, openvino), pinned

Every peer runs the authors' per-frame pipeline around the network, as the eager PyTorch row does: cv2 resize,
numpy normalise, the network, the numpy controller (nav/bench/pipelines.py's pipeline_peer around `runner` here).
The network is `convert.torch_reference`'s ViT with the project's MLP head and an argmax (or a ResNet-50 cut of
convert.torch_resnet_reference with the same head), a ViT's position embedding resized once for the input size
(what an exported model has to do: the ONNX graph has a fixed input shape), built from the same seed as the eager
row (nav/bench/models.py).
- torch.compile: `torch.compile(model)` (inductor, default mode), run under `torch.no_grad`.
- ONNX Runtime: `torch.onnx.export` (opset 17, the TorchScript exporter), CPU provider, all graph optimisations,
  intra-op threads = torch's thread count.
- OpenVINO: the same ONNX file, compiled for "CPU" with the LATENCY hint and the same thread count; once with
  `INFERENCE_PRECISION_HINT=f32` (openvino-f32) and once with OpenVINO's default precision (openvino: bf16 on a
  CPU with AMX or AVX512-BF16, f32 elsewhere).
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

from nav.bench import models as bench_models

PEERS = ("torch-compile", "onnxruntime", "openvino-f32", "openvino")
# The packages each peer imports beyond torch (the `bench` extra of pyproject.toml pins them).
PEER_PACKAGES = {"torch-compile": (), "onnxruntime": ("onnx", "onnxruntime"), "openvino-f32": ("onnx", "openvino"),
                 "openvino": ("onnx", "openvino")}


def missing_package(peer: str) -> str | None:
    """The first package `peer` needs that does not import here, or None."""
    import importlib.util

    return next((m for m in PEER_PACKAGES[peer] if importlib.util.find_spec(m) is None), None)
ONNX_OPSET = 17


def deployed_model(model, r: int, argmax: bool = True):
    """The reference network (nav/bench/models.py: a ViT cut or a ResNet-50 cut) + MLP head + argmax for one
    R x R input, a ViT's position embedding resized once: (1, 3, R, R) float32 -> (N,) int64 labels,
    N = (R / 8)^2 (argmax=False: the (N, C) log-probabilities)."""
    import torch
    from torch import nn

    backbone, head = bench_models.torch_network(model)  # the eager row's weights (same seed, same order)

    class Deployed(nn.Module):
        def __init__(self):
            super().__init__()
            self.backbone, self.head = backbone, head
            if bench_models.is_vit(model):
                g = r // backbone.patch
                with torch.no_grad():  # (1, 1+N, 384), the bicubic resize done here instead of in every frame
                    pos = backbone.interpolate_pos_encoding(g * g, r, r).detach().clone()
                self.register_buffer("pos", pos)

        def forward(self, x):  # (1, 3, R, R) -> (N,)
            b = self.backbone
            if bench_models.is_vit(model):
                t = b.patch_embed(x)  # (1, N, 384)
                t = torch.cat([b.cls_token.expand(x.shape[0], -1, -1), t], dim=1) + self.pos
                for blk in b.blocks:
                    t, _ = blk(t)
                feats = b.norm(t)[0, 1:]  # (N, 384)
            else:
                feats = bench_models.torch_patch_features(model, b, x)  # (N, 512)
            logp = self.head(feats)  # (N, C)
            return logp.argmax(-1) if argmax else logp

    return Deployed().eval()


def export_onnx(model, r: int, path: Path) -> Path:
    import torch

    x = torch.zeros(1, 3, r, r)
    # The TorchScript exporter warns that it is deprecated: it is the one that writes a plain opset-17 graph from
    # this model without onnxscript, and the benchmark's output should stay one table.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(model, (x,), str(path), opset_version=ONNX_OPSET, input_names=["image"],
                          output_names=["labels"], dynamo=False)
    return path


def runner(peer: str, model, r: int, threads: int, argmax: bool = True):
    """(labels of one (1, 3, R, R) float32 array, version info) for one peer (argmax=False: log-probabilities)."""
    import torch

    net = deployed_model(model, r, argmax)
    if peer == "torch-compile":
        import torch._inductor.config

        # Inductor compiles in a pool of forked workers by default; this process has JAX loaded (nav.bench,
        # the tests), and forking a multithreaded JAX process can deadlock. One thread: no fork.
        torch._inductor.config.compile_threads = 1
        compiled = torch.compile(net)

        def run(x):
            with torch.no_grad():
                return compiled(torch.from_numpy(x)).numpy()

        return run, {"torch": torch.__version__, "torch_compile": "inductor, default mode"}
    tmp = tempfile.TemporaryDirectory(prefix="vitjax_peer_")
    path = export_onnx(net, r, Path(tmp.name) / "model.onnx")
    if peer == "onnxruntime":
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # ORT's pool threads busy-wait for work after each run by default; in a paired round they would keep
        # spinning while the other pipelines run and slow them (measured: eager PyTorch at 480 2.35 -> 0.67 im/s).
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
        session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        run = lambda x: session.run(None, {"image": x})[0]
        info = {"onnxruntime": ort.__version__}
    elif peer in ("openvino", "openvino-f32"):
        import openvino as ov

        config = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": threads}
        if peer == "openvino-f32":
            config["INFERENCE_PRECISION_HINT"] = "f32"
        compiled = ov.Core().compile_model(str(path), "CPU", config)
        request = compiled.create_infer_request()

        def run(x):
            request.infer({0: x})
            return request.get_output_tensor(0).data

        info = {"openvino": ov.get_version(),
                "openvino_precision": compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()}
    else:
        raise ValueError(f"unknown peer {peer!r}, expected one of {PEERS}")
    run.tmp = tmp  # the ONNX file lives as long as the runner (OpenVINO may map it)
    return run, info | {"onnx_opset": ONNX_OPSET}
