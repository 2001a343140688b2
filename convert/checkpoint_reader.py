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

Every entry of the state_dict must be a dense float tensor (`weight_problem` says what is not: a non-tensor, a
sparse, nested, quantized, integer, bool, complex or meta tensor), named by a printable string key that no
other entry shares once `module.` is stripped. float16, bfloat16, float8 and float64 weights are converted to
float32 (float64 rounded; a value beyond float32's range is refused); NaN and Inf are refused. `load` checks
all that without touching a tensor's values (the file is memory-mapped where torch allows it), so a caller can
check shapes before `to_numpy` reads them: a small file holding a stride-0 view of a huge shape is refused by
its shape, never expanded. Every refusal is one line naming the file, and the key where there is one.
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
            try:  # mmap: values are read only when used, so a huge mis-shaped tensor is refused unread
                return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
            except RuntimeError as e:
                if "mmap can only be used" not in str(e):  # a legacy (pre-zip) file: read it whole
                    raise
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


MAX_KEY = 200  # characters of a state_dict name; DINO's longest is 26


def listing(items, limit=6) -> str:
    items = sorted(items)
    return ", ".join(items[:limit]) + (f" (+{len(items) - limit} more)" if len(items) > limit else "")


def _check_keys(sd: dict) -> None:
    for key in sd:
        if not isinstance(key, str):
            raise CheckpointError(f"a key that is not a string: {ascii(key)[:80]} ({type(key).__name__})")
        if len(key) > MAX_KEY or not key.isprintable():
            shown = ascii(key[:60]) + ("..." if len(key) > 60 else "")
            raise CheckpointError(f"a key that is not a state_dict name: {shown} ({len(key)} characters)")


def unwrap(obj) -> tuple[dict, str, list[str]]:
    """(flat state_dict, layout name, dropped keys) from whatever torch.load returned."""
    if not isinstance(obj, dict):
        raise CheckpointError(f"not a checkpoint: the file holds a {type(obj).__name__}, not a dict of tensors")
    layout = "state_dict"
    if "teacher" in obj:
        obj, layout = obj["teacher"], "dino-training-teacher"
        if not isinstance(obj, dict):
            raise CheckpointError(f"not a checkpoint: its teacher is a {type(obj).__name__}, not a dict of tensors")
    elif not _is_tensor_dict(obj):
        for wrapper in ("state_dict", "model"):
            if _is_tensor_dict(obj.get(wrapper)):
                obj, layout = obj[wrapper], f"wrapped-{wrapper}"
                break
    if not obj:
        raise CheckpointError("not a checkpoint: no dict of tensors found")
    _check_keys(obj)
    sd, original = {}, {}
    for name, value in obj.items():
        key = name[len("module.") :] if name.startswith("module.") else name
        if key in sd:
            raise CheckpointError(f"two entries for {key}: {original[key]} and {name}")
        sd[key], original[key] = value, name
    dropped = []
    if any(k.startswith("backbone.") for k in sd):  # DINO's MultiCropWrapper: backbone + projection head
        dropped = sorted(k for k in sd if not k.startswith("backbone."))
        sd = {k[len("backbone.") :]: v for k, v in sd.items() if k.startswith("backbone.")}
    for k in ("head.weight", "head.bias", "fc.weight", "fc.bias"):  # timm's / torchvision's classifier
        if k in sd:
            dropped.append(k)
            del sd[k]
    return sd, layout, dropped


WEIGHTS_MUST_BE = "weights must be dense float tensors"


def weight_problem(value) -> tuple[str, str] | None:
    """None for a dense float tensor with values (what every state_dict entry must be); else (what it is not,
    what it is), e.g. ("not dense tensors", "sparse_coo"), ("not float tensors", "int64"). Reads no values."""
    import torch

    if not isinstance(value, torch.Tensor):
        return "not tensors", type(value).__name__
    if value.is_nested:
        return "not dense tensors", "nested"
    if value.layout != torch.strided:
        return "not dense tensors", str(value.layout).removeprefix("torch.")  # sparse_coo, sparse_csr, ...
    dtype = str(value.dtype).removeprefix("torch.")
    if value.is_quantized:
        return "not float tensors", f"quantized {dtype}"
    if not value.is_floating_point():
        return "not float tensors", dtype  # int64, bool, complex64, ...
    if value.device.type != "cpu":  # map_location="cpu" moved every real device: a meta tensor has no values
        return "tensors without values", value.device.type
    return None


def check_weights(sd: dict) -> None:
    """Refuse, in one line naming the keys, every entry that `weight_problem` finds wrong."""
    found: dict[str, list[str]] = {}
    for k, v in sd.items():
        problem = weight_problem(v)
        if problem:
            found.setdefault(problem[0], []).append(f"{k} ({problem[1]})")
    if found:
        groups = [f"{what}: {listing(keys)}" for what, keys in found.items()]
        raise CheckpointError("; ".join([WEIGHTS_MUST_BE, *groups]))


def to_numpy(sd: dict) -> dict[str, np.ndarray]:
    """float32 numpy arrays (copies, not views of the file) of entries `check_weights` accepted; NaN, Inf and
    float64 values beyond float32's range are refused by name."""
    import torch

    check_weights(sd)
    non_finite, overflow, out = [], [], {}
    for k, v in sd.items():
        t = v.detach()
        a = t.to(torch.float32).numpy()
        if not np.isfinite(a).all():
            (overflow if bool(torch.isfinite(t.to(torch.float64)).all()) else non_finite).append(k)  # exact
            continue
        out[k] = a.copy() if t.dtype == torch.float32 else a
    if non_finite:
        raise CheckpointError(f"tensors with NaN or Inf values: {listing(non_finite)}")
    if overflow:
        raise CheckpointError(f"values beyond float32's range (|x| > 3.4e38): {listing(overflow)}")
    return out


def source_depth(names) -> int:
    """Number of transformer blocks named in a state_dict (blocks.<i>.*): max index + 1."""
    idx = [int(m.group(1)) for n in names if (m := re.match(r"blocks\.(\d+)\.", n))]
    return max(idx) + 1 if idx else 0


def load(path) -> tuple[dict, str, list[str]]:
    """(DINO-named torch tensors, layout, dropped keys) for the checkpoint at `path`: every entry a dense float
    tensor under a checked key; no values read yet (check shapes, then `to_numpy`)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    obj = torch_load(path)  # its errors name the file
    try:
        sd, layout, dropped = unwrap(obj)
        sd = drop_counters(sd)
        check_weights(sd)
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from None
    return sd, layout, dropped


def read(path) -> tuple[dict[str, np.ndarray], str, list[str]]:
    """(DINO-named float32 arrays, layout, dropped keys) for the checkpoint at `path`."""
    sd, layout, dropped = load(path)
    try:
        return to_numpy(sd), layout, dropped
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from None


def drop_counters(sd: dict) -> dict:
    """sd without BatchNorm's `<bn>.num_batches_tracked`: integer scalars, no weights. Anything else under that
    name (a float, a vector) stays and is refused by check_weights or the key check."""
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
