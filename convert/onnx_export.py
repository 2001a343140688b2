"""A trained segmenter as one ONNX graph, for the runtimes a deployer already has (ONNX Runtime, OpenVINO).

    net = deployed(*torch_network(vitjax.load("runs/sim")), resolution=240, vit=True)
    export_graph(net, 240, path)                              # the graph alone (the benchmark's peers)
    write(vitjax.load("runs/sim"), 240, "sim_240.onnx")       # + the metadata nav.run reads, atomically

The graph is `torch.onnx.export` (opset 17, the TorchScript exporter) of the project's PyTorch reference network,
convert/torch_reference.py's ViT or convert/torch_resnet_reference.py's ResNet cut, with the authors' head, holding
the model's weights through the converters' own name tables (convert/dino_names.py, convert/resnet_names.py). A
ViT's position embedding is resized once for R (the graph has a fixed input shape), as the PyTorch pipeline does.

Inputs, outputs and metadata: convert/onnx_format.py. A file is ours to overwrite only when it carries that
metadata.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from convert import dino_names, onnx_format, resnet_names
from convert.onnx_format import OUTPUTS
from convert.torch_reference import VisionTransformer, head_from_params
from convert.torch_resnet_reference import ResNet50Cut
from vitjax import atomic_dir, backbones, resnet

ONNX_OPSET = 17


def torch_network(model) -> tuple[nn.Module, nn.Module]:
    """(backbone, head) reference modules in eval mode holding a loaded model's (vitjax.load) weights; strict:
    every torch parameter and buffer comes from the model."""
    cfg = model.config.backbone
    if isinstance(cfg, resnet.ResNetConfig):
        backbone = ResNet50Cut(cfg.arch)
        state = resnet_names.to_torchvision({"params": model.params["backbone"],
                                             backbones.STATS: model.params[backbones.STATS]})
    else:
        backbone = VisionTransformer(depth=cfg.depth, patch=cfg.patch_size, dim=cfg.dim, heads=cfg.num_heads,
                                     hidden=cfg.mlp_dim, grid=cfg.pos_grid)
        state = dino_names.to_dino(model.params["backbone"])
    ours = {k: torch.from_numpy(np.array(v)) for k, v in state.items()}
    theirs = backbone.state_dict()
    untouched = sorted(k for k in theirs if k not in ours and not k.endswith("num_batches_tracked"))
    if untouched or set(ours) - set(theirs):
        raise ValueError(f"the model's weights do not fill the reference network: missing {untouched[:3]}, "
                         f"unexpected {sorted(set(ours) - set(theirs))[:3]}")
    backbone.load_state_dict(ours, strict=False)  # strict but for BatchNorm's step counter, unused in eval
    return backbone.eval(), head_from_params(model.params["head"]).eval()


class Deployed(nn.Module):
    """(1, 3, R, R) -> the `outputs` (OUTPUTS or one of them) of one R x R input; the ViT's position embedding
    resized once here instead of in every frame."""

    def __init__(self, backbone: nn.Module, head: nn.Module, resolution: int, vit: bool,
                 outputs: tuple[str, ...] = OUTPUTS):
        super().__init__()
        self.backbone, self.head, self.vit, self.outputs = backbone, head, vit, tuple(outputs)
        if vit:
            g = resolution // backbone.patch
            with torch.no_grad():  # (1, 1+N, 384)
                self.register_buffer("pos", backbone.interpolate_pos_encoding(g * g, resolution, resolution)
                                     .detach().clone())

    def features(self, x):  # (1, 3, R, R) -> (N, D)
        b = self.backbone
        if self.vit:
            t = b.patch_embed(x)  # (1, N, 384)
            t = torch.cat([b.cls_token.expand(x.shape[0], -1, -1), t], dim=1) + self.pos
            for blk in b.blocks:
                t, _ = blk(t)
            return b.norm(t)[0, 1:]
        feats = b(x)[0]  # (D, R/8, R/8)
        return feats.permute(1, 2, 0).reshape(-1, feats.shape[0])

    def forward(self, x):
        logp = self.head(self.features(x))  # (N, C)
        found = {"labels": logp.argmax(-1), "log_probs": logp}
        out = tuple(found[k] for k in self.outputs)
        return out[0] if len(out) == 1 else out


def deployed(backbone: nn.Module, head: nn.Module, resolution: int, vit: bool,
             outputs: tuple[str, ...] = OUTPUTS) -> Deployed:
    return Deployed(backbone, head, resolution, vit, outputs).eval()


def export_graph(net: Deployed, resolution: int, path: Path) -> Path:
    """`net` as an ONNX file at `path` (overwritten: a temporary or a file the caller owns)."""
    x = torch.zeros(1, 3, resolution, resolution)
    # The TorchScript exporter warns that it is deprecated: it is the one that writes a plain opset-17 graph from
    # this model without onnxscript.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(net, (x,), str(path), opset_version=ONNX_OPSET, input_names=[onnx_format.INPUT],
                          output_names=list(net.outputs), dynamo=False)
    return Path(path)


def metadata(model, resolution: int) -> dict[str, str]:
    return {onnx_format.FORMAT_KEY: onnx_format.FORMAT, "resolution": str(resolution),
            "class_names": json.dumps(list(model.class_names)), "backbone": backbones.name(model.config.backbone),
            "source": json.dumps(model.source)}


def owner(path: Path) -> str | None:
    """None when `path` is an ONNX file this module wrote (onnx_format's metadata), else why not."""
    try:
        onnx_format.read_metadata(path)
    except onnx_format.OnnxModelError:
        return "is not an ONNX file that python -m convert.flax_to_onnx wrote"
    return None


def write(model, resolution: int, out, *, overwrite: bool = False, inputs=(), verify=None) -> Path:
    """The model at R x R as an ONNX file with metadata, renamed into place; OutputRefused by the overwrite rule
    (vitjax/atomic_dir.py) for an input, a foreign file or an existing one without `overwrite`. verify(path), if
    given, sees the finished file before the rename: what it raises leaves `out` as it was."""
    import onnx

    net = deployed(*torch_network(model), resolution, vit=not isinstance(model.config.backbone, resnet.ResNetConfig))
    with atomic_dir.atomic_file(out, overwrite=overwrite, owner=owner, inputs=inputs, flag="--out") as tmp:
        export_graph(net, resolution, tmp)
        graph = onnx.load(str(tmp))
        for key, value in metadata(model, resolution).items():
            graph.metadata_props.add(key=key, value=value)
        onnx.save(graph, str(tmp))
        if verify is not None:
            verify(tmp)
    return Path(out)


def parity(model, path: Path, images: np.ndarray) -> dict:
    """ONNX Runtime on the file against the model's own log-probabilities (segmenter.log_probs, float32) for
    (K, R, R, 3) uint8 images: {"max_abs_log_prob_diff", "same_class" (fraction of patches), "patches"}."""
    import onnxruntime as ort

    from vitjax import preprocess

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ours = np.asarray(model.log_probs(images))  # (K, g, g, C)
    k, g, _, c = ours.shape
    diff, same = 0.0, 0
    for image, want in zip(images, ours.reshape(k, g * g, c)):
        x = np.ascontiguousarray(preprocess.normalize_uint8(image).transpose(2, 0, 1)[None])  # (1, 3, R, R)
        labels, logp = session.run(list(OUTPUTS), {onnx_format.INPUT: x})
        diff = max(diff, float(np.max(np.abs(logp - want))))
        same += int(np.sum(labels == want.argmax(-1)))
    return {"max_abs_log_prob_diff": diff, "same_class": same / (k * g * g), "patches": k * g * g}
