"""Write a randomly initialised ViT-S/8 (or ResNet-50) in DINO's exact checkpoint format, a stand-in for the real weights.

    python -m convert.random_dino --out runs/random_dino_vits8.pth [--depth 12] [--seed 0] [--overwrite]
    python -m convert.random_dino --arch resnet50 --out runs/random_dino_resnet50.pth    # dino_resnet50_pretrain.pth

The ResNet-50 stand-in has torchvision's names and shapes without `fc` (conv1 ... layer4, BatchNorm running
statistics and int64 num_batches_tracked counters), He-scaled weights and non-trivial statistics
(convert/torch_resnet_reference.py: resnet50_state_dict).

The file has the keys, shapes and dtypes of `dino_deitsmall8_300ep_pretrain.pth` (a plain state_dict of float32
tensors) with DINO's initialisation, so the whole pipeline can be tried before the real file is at hand. Its
features are random: the paper's results need the DINO weights, supplied by the user.

An existing --out is kept unless --overwrite is given, and even then replaced only when it is a stand-in this
command wrote (or an empty file): a real checkpoint has the very same keys, so the stand-in is recognised by a
mark in the state_dict's `_metadata` (the per-module record torch keeps beside the tensors, which
`load_state_dict` reads only for its "version" entries). The file is written beside --out and renamed into place.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import jax

from convert import dino_names
from convert.checkpoint_reader import NEEDS_TORCH
from vitjax import vit
from vitjax.atomic_dir import OutputRefused, atomic_file
from cli.exit_codes import EXIT_REFUSED

MARK = ("vitjax", "convert.random_dino")  # key, value in state_dict._metadata[""]


def stand_in_owner(path: Path) -> str | None:
    """None when `path` may be replaced: an empty file or one this command wrote; else why not."""
    import torch

    if path.is_dir():
        return "is a directory, not a checkpoint file"
    if not path.is_file():
        return "is not a regular file"
    if path.stat().st_size == 0:
        return None  # holds nothing to lose
    try:  # weights_only: a hostile file runs no code; mmap: the real 87 MB file is not read just to be refused
        sd = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:  # not a torch file at all: certainly not ours
        sd = None
    meta = getattr(sd, "_metadata", None)
    if isinstance(meta, dict) and isinstance(meta.get(""), dict) and meta[""].get(MARK[0]) == MARK[1]:
        return None
    return "is not a stand-in written by convert.random_dino (it may be a real checkpoint)"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m convert.random_dino", description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--arch", choices=("vit", "resnet50"), default="vit")
    parser.add_argument("--depth", type=int, default=12, help="ViT blocks")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing stand-in written by this command")
    args = parser.parse_args(argv)
    if not 1 <= args.depth <= 12:
        print(f"random_dino: error: --depth must be 1..12, got {args.depth}", file=sys.stderr)
        return EXIT_REFUSED
    try:
        import torch
    except ImportError:
        print(f"random_dino: error: {NEEDS_TORCH}", file=sys.stderr)
        return EXIT_REFUSED

    if args.arch == "resnet50":
        from convert.torch_resnet_reference import resnet50_state_dict

        state_dict = collections.OrderedDict(resnet50_state_dict(args.seed))
        n = sum(v.numel() for k, v in state_dict.items() if not k.endswith(("running_mean", "running_var",
                                                                              "num_batches_tracked")))
        what = f"random DINO ResNet-50, {n:,} parameters"
    else:
        params = vit.init(jax.random.key(args.seed), vit.ViTConfig(depth=args.depth))
        state_dict = collections.OrderedDict((k, torch.tensor(v)) for k, v in dino_names.to_dino(params).items())
        what = f"random DINO ViT-S/8, {args.depth} blocks, {vit.param_count(params):,} parameters"
    state_dict._metadata = collections.OrderedDict({"": {MARK[0]: MARK[1]}})
    try:
        with atomic_file(args.out, overwrite=args.overwrite, owner=stand_in_owner, flag="--out") as tmp:
            torch.save(state_dict, tmp)
    except OutputRefused as e:
        print(f"random_dino: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except OSError as e:
        print(f"random_dino: error: cannot write {args.out}: {e.strerror or e}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}: {what}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
