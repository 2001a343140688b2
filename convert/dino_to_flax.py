"""Convert a DINO ViT-S/8 or ResNet-50 PyTorch checkpoint into a vitjax backbone directory.

    python -m convert.dino_to_flax --checkpoint dino_deitsmall8_300ep_pretrain.pth --out runs/dino_vits8_3 --blocks 3
    python -m convert.dino_to_flax --checkpoint dino_resnet50_pretrain.pth --out runs/dino_cnn24 --arch cnn24

--arch: vit (a ViT file; --blocks cuts it), cnn24 or cnn32 (the paper's ResNet-50 cuts, vitjax/resnet.py); by
default the family is read off the keys, and a ResNet-50 file then needs --arch to say which cut. cnn32's
`upsample` and `refine` layers are not in a ResNet-50 file: they start from torch's default initialisation
(seed --seed) and are named in meta.json's source record.

Accepts the plain DINO state_dict, DINO's training checkpoint (teacher taken) and timm's names. Every key and
shape is checked against the architecture before anything is written; a refusal is one line on stderr and exit
code 2. The output (orbax params + meta.json) is written to a temporary directory and renamed into place, so an
existing --out is never half-overwritten. It is kept unless --overwrite is given, and even then replaced only when
it is empty or a backbone directory this converter wrote; never when it is or contains the --checkpoint, nor the
current directory or a parent of it (vitjax/atomic_dir.py).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from convert.dino_conversion import ARCHS, ConversionError, convert
from vitjax.atomic_dir import OutputRefused
from cli.exit_codes import EXIT_REFUSED


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m convert.dino_to_flax", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, type=Path, help="DINO/timm ViT-S/8 .pth file")
    parser.add_argument("--out", required=True, type=Path, help="output directory (orbax params + meta.json)")
    parser.add_argument("--blocks", type=int, default=None, help="keep the first N blocks (default: all)")
    parser.add_argument("--arch", choices=ARCHS, default="auto",
                        help="vit, or the ResNet-50 cut cnn24|cnn32 (default: the family read off the keys)")
    parser.add_argument("--seed", type=int, default=0, help="initialisation of cnn32's upsample/refine layers")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = parser.parse_args(argv)
    try:
        info = convert(args.checkpoint, args.out, args.blocks, args.overwrite, args.arch, args.seed)
    except (ConversionError, OutputRefused) as e:  # store.OutputRefused is an OutputRefused too
        print(f"dino_to_flax: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except OSError as e:
        print(f"dino_to_flax: error: cannot write {args.out}: {e.strerror or e}", file=sys.stderr)
        return 1
    dropped = f", dropped {len(info['dropped_keys'])} non-backbone keys" if info["dropped_keys"] else ""
    if "arch" in info:
        fresh = f", initialised {' and '.join(info['initialised'])}" if info["initialised"] else ""
        print(f"wrote {args.out}: ResNet-50 cut {info['arch']}, {info['param_count']:,} parameters, from "
              f"{info['file']} ({info['layout']}, sha256 {info['sha256'][:12]}){dropped}{fresh}")
        return 0
    print(
        f"wrote {args.out}: {info['depth']} of {info['source_depth']} blocks, {info['param_count']:,} parameters, "
        f"from {info['file']} ({info['layout']}, sha256 {info['sha256'][:12]}){dropped}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
