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

from convert import checkpoint_reader
from convert.dino_export import export
from vitjax import store
from vitjax.atomic_dir import OutputRefused
from cli.exit_codes import EXIT_REFUSED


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
