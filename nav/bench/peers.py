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
from pathlib import Path

from nav.bench import models as bench_models
from nav.robot.onnx_policy import RUNTIME_PACKAGES

PEERS = ("torch-compile", "onnxruntime", "openvino-f32", "openvino")
# The packages each peer imports beyond torch (the `bench` extra of pyproject.toml pins them).
PEER_PACKAGES = {"torch-compile": (), **RUNTIME_PACKAGES}


def missing_package(peer: str) -> str | None:
    """The first package `peer` needs that does not import here, or None."""
    import importlib.util

    return next((m for m in PEER_PACKAGES[peer] if importlib.util.find_spec(m) is None), None)


def deployed_model(model, r: int, argmax: bool = True):
    """The reference network (nav/bench/models.py: a ViT cut or a ResNet-50 cut) + MLP head + argmax for one
    R x R input, a ViT's position embedding resized once (convert/onnx_export.py's Deployed, the graph that
    convert.flax_to_onnx exports): (1, 3, R, R) float32 -> (N,) int64 labels, N = (R / 8)^2 (argmax=False: the
    (N, C) log-probabilities)."""
    from convert import onnx_export

    backbone, head = bench_models.torch_network(model)  # the eager row's weights (same seed, same order)
    return onnx_export.deployed(backbone, head, r, bench_models.is_vit(model),
                                outputs=("labels",) if argmax else ("log_probs",))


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
    from convert import onnx_export
    from nav.robot.onnx_policy import open_runtime

    tmp = tempfile.TemporaryDirectory(prefix="vitjax_peer_")
    path = onnx_export.export_graph(net, r, Path(tmp.name) / "model.onnx")
    run_outputs, info = open_runtime(path, peer, threads, outputs=net.outputs)  # ValueError for another peer
    run = lambda x: run_outputs(x)[0]  # noqa: E731
    run.tmp = tmp  # the ONNX file lives as long as the runner (OpenVINO may map it)
    return run, info | {"onnx_opset": onnx_export.ONNX_OPSET}
