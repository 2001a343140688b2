"""Export a vitjax DINO pretraining (student, teacher, centre) as DINO's training checkpoint, for PyTorch users.

    python -m convert.flax_to_dino --dino runs/pretrain/dino --out runs/pretrain/checkpoint.pth

--dino is the `dino/` directory `python -m train.pretrain` writes at the end (vitjax/dino_model.py). The .pth
has main_dino.py's layout, loadable with `torch.load(..., weights_only=True)`:

    {"student": {"module.backbone.<name>": ..., "module.head.<name>": ...},   (DDP-wrapped in DINO)
     "teacher": {"backbone.<name>": ..., "head.<name>": ...},
     "epoch": int, "dino_loss": {"center": (1, out_dim)}}

Backbone names are DINO's state_dict names (convert/dino_names.py); head names are DINOHead's: mlp.{0,2,4}.weight
(out, in) / .bias, last_layer.weight_g (out_dim, 1), last_layer.weight_v (out_dim, 256). No optimizer state
(optax's layout is not torch's). `python -m convert.dino_to_flax --checkpoint FILE.pth` reads the teacher back.
The file is written beside --out and renamed into place; an existing --out is replaced only with --overwrite and
only when it is a file this command wrote (recognised by the "vitjax" entry it carries).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from convert import checkpoint_reader, dino_names
from vitjax import dino_head, dino_model, param_tree, store
from vitjax.atomic_dir import OutputRefused, atomic_file
from cli.exit_codes import EXIT_REFUSED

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
    """DINO's training checkpoint dict of torch tensors (module docstring)."""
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m convert.flax_to_dino", description=__doc__.split("\n")[0])
    parser.add_argument("--dino", required=True, type=Path, help="the dino/ directory of a train.pretrain run")
    parser.add_argument("--out", required=True, type=Path, help="the .pth file to write")
    parser.add_argument("--overwrite", action="store_true", help="replace an --out this command wrote")
    args = parser.parse_args(argv)
    try:
        import torch  # noqa: F401
    except ImportError:
        print(f"flax_to_dino: error: writing .pth files {checkpoint_reader.NEEDS_TORCH}", file=sys.stderr)
        return EXIT_REFUSED
    try:
        info = export(args.dino, args.out, overwrite=args.overwrite)
    except (store.CheckpointFormatError, OutputRefused) as e:
        print(f"flax_to_dino: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except OSError as e:
        print(f"flax_to_dino: error: cannot write {args.out}: {e.strerror or e}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"wrote {args.out}: DINO training checkpoint (student, teacher, centre) of epoch {info['epoch']}, "
          f"{info['depth']} blocks, out_dim {info['out_dim']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
