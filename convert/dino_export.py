"""A vitjax DINO pretraining (student, teacher, centre) as DINO's training checkpoint: the names both ways and the
.pth export behind `python -m convert.flax_to_dino` (its docstring gives the layout) and train.pretrain's
checkpoint.pth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from convert import checkpoint_reader, dino_names
from vitjax import dino_head, dino_model, param_tree
from vitjax.atomic_dir import atomic_file

MARK = {"writer": "convert.flax_to_dino"}  # the checkpoint's "vitjax" entry: what --overwrite may replace


def head_to_dino(params: dict) -> dict[str, np.ndarray]:
    """Our DINO head params -> DINOHead state_dict names (kernels transposed to torch's (out, in))."""
    out = {}
    for name, value in param_tree.flatten(params).items():
        value = np.asarray(value, np.float32)
        if name.endswith(".kernel"):
            out[name[: -len("kernel")] + "weight"] = np.ascontiguousarray(value.T)
        else:  # biases, and the weight-normed last layer (already in torch's layout)
            out[name] = value
    return out


def head_from_dino(state_dict: dict, config: dino_head.DINOHeadConfig) -> dict:
    """The inverse of head_to_dino for a head of `config`, checked strictly (names and shapes)."""
    expected = head_to_dino(param_tree.unflatten({k: np.zeros(s, np.float32) for k, s in param_tree.flatten(
        dino_head.param_shapes(config)).items()}))
    report = param_tree.mismatch_report({k: np.shape(v) for k, v in state_dict.items()},
                                        {k: v.shape for k, v in expected.items()})
    if report:
        raise checkpoint_reader.CheckpointError(f"not a DINO head of {config}: {report}")
    flat = {}
    for name in param_tree.flatten(dino_head.param_shapes(config)):
        if name.endswith(".kernel"):
            flat[name] = np.ascontiguousarray(np.asarray(state_dict[name[: -len("kernel")] + "weight"], np.float32).T)
        else:
            flat[name] = np.asarray(state_dict[name], np.float32)
    return param_tree.unflatten(flat)


def model_to_dino(params: dict) -> dict[str, np.ndarray]:
    """{"backbone", "head"} -> one MultiCropWrapper state_dict: backbone.<name>, head.<name>."""
    back = {f"backbone.{k}": v for k, v in dino_names.to_dino(params["backbone"]).items()}
    return back | {f"head.{k}": v for k, v in head_to_dino(params["head"]).items()}


def model_from_dino(state_dict: dict, vit_config, head_config: dino_head.DINOHeadConfig) -> dict:
    """The inverse of model_to_dino (a MultiCropWrapper state_dict of numpy arrays) -> {"backbone", "head"}."""
    def part(prefix):
        return {k[len(prefix):]: np.asarray(v) for k, v in state_dict.items() if k.startswith(prefix)}

    return {"backbone": dino_names.from_dino(part("backbone."), vit_config),
            "head": head_from_dino(part("head."), head_config)}


def checkpoint(student: dict, teacher: dict, center, epoch: int) -> dict:
    """DINO's training checkpoint dict of torch tensors (the layout: convert/flax_to_dino.py's docstring)."""
    import torch

    def tensors(sd, prefix=""):
        return {prefix + k: torch.from_numpy(np.array(v, np.float32)) for k, v in sd.items()}

    return {"student": tensors(model_to_dino(student), "module."), "teacher": tensors(model_to_dino(teacher)),
            "epoch": int(epoch), "dino_loss": {"center": torch.from_numpy(np.array(center, np.float32))},
            "vitjax": dict(MARK)}


def _ours(path: Path) -> str | None:
    """None when `path` may be replaced: an empty file or a checkpoint this command wrote."""
    if not path.is_file():
        return "is not a regular file"
    if path.stat().st_size == 0:
        return None
    try:
        obj = checkpoint_reader.torch_load(path)
    except checkpoint_reader.CheckpointError:
        obj = None
    if isinstance(obj, dict) and obj.get("vitjax") == MARK:
        return None
    return "is not a checkpoint written by convert.flax_to_dino (it may be DINO's own)"


def export(dino_dir, out, *, overwrite: bool = False) -> dict:
    """Read a dino/ directory and write its .pth; returns {"epoch", "out_dim", "depth"}."""
    import torch

    record, state = dino_model.load(dino_dir)
    data = checkpoint(state["student"], state["teacher"], state["center"], record["epoch"])
    with atomic_file(out, overwrite=overwrite, owner=_ours, inputs=[("--dino", dino_dir)], flag="--out") as tmp:
        torch.save(data, tmp)
    return {"epoch": record["epoch"], "out_dim": record["head"]["out_dim"], "depth": record["vit"]["depth"]}
