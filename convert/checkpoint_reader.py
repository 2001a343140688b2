"""Read a PyTorch ViT-S/8 or ResNet-50 checkpoint safely and reduce it to a flat DINO-named dict of numpy arrays.

Accepted layouts (all loaded with `torch.load(..., weights_only=True)`, which never runs pickled code):
- the plain DINO backbone state_dict (`dino_deitsmall8_300ep_pretrain.pth`), and timm's state_dict for
  `vit_small_patch8_224.dino` (same names; a timm classifier `head.weight/bias` is dropped);
- DINO's training checkpoint: a dict with `teacher` and `student` (the teacher is taken), keys prefixed
  `module.` and/or `backbone.`; the DINO projection head (`head.*` beside `backbone.*`) is dropped;
- a state_dict wrapped under `state_dict` or `model`;
- DINO's ResNet-50 (`dino_resnet50_pretrain.pth`): a torchvision resnet50 state_dict without `fc`. BatchNorm's
  integer `num_batches_tracked` counters are dropped (with momentum 0.1 torch never reads them), and so is a
  torchvision classifier `fc.weight/bias`.
DINO's training checkpoint also pickles its `args` as an `argparse.Namespace`: that one plain-data class is
allowed to the weights-only unpickler; any other class or function in the file is refused.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import warnings
from pathlib import Path

import numpy as np


NEEDS_TORCH = "needs torch: pip install -e '.[torch]'"  # the README's install of the optional extra


class CheckpointError(ValueError):
    """A file that is not an acceptable checkpoint. The message is one line."""


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _one_line(e: Exception) -> str:
    text = str(e)
    if text.startswith("Weights only load failed"):  # keep torch's reason, drop its boilerplate paragraphs
        parts = [p for p in text.split("\n\n") if p.strip() and not p.startswith(("Weights only", "Check the doc"))]
        text = parts[0] if parts else "weights-only unpickler refused the file"
    text = " ".join(text.split())
    return text[:300] + ("..." if len(text) > 300 else "") or type(e).__name__


def torch_load(path: Path):
    try:
        import torch
    except ImportError:
        raise CheckpointError(f"reading .pth files {NEEDS_TORCH}") from None
    try:
        with warnings.catch_warnings(), torch.serialization.safe_globals([argparse.Namespace]):
            warnings.simplefilter("ignore")  # e.g. torch's pickle-protocol notice: the error line says enough
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle, zip and torch errors all mean the same here: not a loadable checkpoint
        found = re.search(r"(?:Unsupported global: GLOBAL|unsupported GLOBAL) ([\w.]+)", str(e))
        if found:
            raise CheckpointError(
                f"{path} holds pickled code or objects ({found.group(1)}) that a weights-only load refuses; "
                "export a plain state_dict of tensors"
            ) from None
        raise CheckpointError(f"{path} is not a readable PyTorch checkpoint: {_one_line(e)}") from None


def _is_tensor_dict(obj) -> bool:
    import torch

    return isinstance(obj, dict) and bool(obj) and any(isinstance(v, torch.Tensor) for v in obj.values())


def unwrap(obj) -> tuple[dict, str, list[str]]:
    """(flat state_dict, layout name, dropped keys) from whatever torch.load returned."""
    if not isinstance(obj, dict):
        raise CheckpointError(f"not a checkpoint: the file holds a {type(obj).__name__}, not a dict of tensors")
    layout = "state_dict"
    if "teacher" in obj:
        obj, layout = obj["teacher"], "dino-training-teacher"
    elif not _is_tensor_dict(obj):
        for wrapper in ("state_dict", "model"):
            if _is_tensor_dict(obj.get(wrapper)):
                obj, layout = obj[wrapper], f"wrapped-{wrapper}"
                break
    if not isinstance(obj, dict) or not obj:
        raise CheckpointError("not a checkpoint: no dict of tensors found")
    sd = {}
    for key, value in obj.items():
        key = str(key)
        key = key[len("module.") :] if key.startswith("module.") else key
        sd[key] = value
    dropped = []
    if any(k.startswith("backbone.") for k in sd):  # DINO's MultiCropWrapper: backbone + projection head
        dropped = sorted(k for k in sd if not k.startswith("backbone."))
        sd = {k[len("backbone.") :]: v for k, v in sd.items() if k.startswith("backbone.")}
    for k in ("head.weight", "head.bias", "fc.weight", "fc.bias"):  # timm's / torchvision's classifier
        if k in sd:
            dropped.append(k)
            del sd[k]
    return sd, layout, dropped


def to_numpy(sd: dict) -> dict[str, np.ndarray]:
    """float32 numpy arrays; non-tensors, non-float tensors and non-finite values are refused by name."""
    import torch

    bad_type, non_finite, out = [], [], {}
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor) or not v.is_floating_point():
            bad_type.append(k)
            continue
        a = v.detach().to(torch.float32).numpy()
        if not np.isfinite(a).all():
            non_finite.append(k)
        out[k] = a
    if bad_type:
        raise CheckpointError(f"entries that are not float tensors: {', '.join(sorted(bad_type)[:6])}")
    if non_finite:
        raise CheckpointError(f"tensors with NaN or Inf values: {', '.join(sorted(non_finite)[:6])}")
    return out


def source_depth(names) -> int:
    """Number of transformer blocks named in a state_dict (blocks.<i>.*): max index + 1."""
    idx = [int(m.group(1)) for n in names if (m := re.match(r"blocks\.(\d+)\.", n))]
    return max(idx) + 1 if idx else 0


def read(path) -> tuple[dict[str, np.ndarray], str, list[str]]:
    """(DINO-named float32 arrays, layout, dropped keys) for the checkpoint at `path`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    sd, layout, dropped = unwrap(torch_load(path))
    return to_numpy(drop_counters(sd)), layout, dropped


def drop_counters(sd: dict) -> dict:
    """sd without BatchNorm's `<bn>.num_batches_tracked`: integer scalars, no weights. Anything else under that
    name (a float, a vector) stays and is refused by to_numpy or the key check."""
    import torch

    def counter(k, v):
        return (k.endswith(".num_batches_tracked") and isinstance(v, torch.Tensor) and v.ndim == 0
                and not v.is_floating_point())

    return {k: v for k, v in sd.items() if not counter(k, v)}


def family(names) -> str | None:
    """"vit" (blocks.<i>.*), "resnet" (torchvision's layer1.0.*) or None, from a state_dict's names."""
    names = list(names)
    if any(n.startswith("blocks.") for n in names):
        return "vit"
    if any(n.startswith("layer1.0.") for n in names):
        return "resnet"
    return None
