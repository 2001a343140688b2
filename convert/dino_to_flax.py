"""Convert a DINO ViT-S/8 PyTorch checkpoint into a vitjax backbone directory.

    python -m convert.dino_to_flax --checkpoint dino_deitsmall8_300ep_pretrain.pth --out runs/dino_vits8_3 --blocks 3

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

from convert import checkpoint_reader, dino_names
from vitjax import param_tree, store, vit
from vitjax.atomic_dir import OutputRefused, check_output
from vitjax.cli_exit import EXIT_REFUSED


class ConversionError(ValueError):
    pass


def select(sd: dict, blocks: int | None) -> tuple[dict, vit.ViTConfig, int]:
    """Validate a DINO-named dict against ViT-S/8 and keep `blocks` blocks: (params, config, source depth)."""
    depth = checkpoint_reader.source_depth(sd)
    if depth == 0:
        raise ConversionError("no transformer blocks (blocks.<i>.*) in the checkpoint: not a ViT state_dict")
    if depth > 12:
        raise ConversionError(f"the checkpoint has {depth} blocks; ViT-S/8 has at most 12")
    found = {k: v.shape for k, v in sd.items()}
    report = param_tree.mismatch_report(found, dino_names.dino_shapes(vit.ViTConfig(depth=depth)))
    if report:
        raise ConversionError(f"not a DINO ViT-S/8 ({depth} blocks) state_dict: {report}")
    n = depth if blocks is None else blocks
    if not 1 <= n <= depth:
        raise ConversionError(f"--blocks {n} is outside 1..{depth} (the checkpoint has {depth} blocks)")
    config = vit.ViTConfig(depth=n)
    return dino_names.from_dino(sd, config), config, depth


def convert(checkpoint, out, blocks: int | None = None, overwrite: bool = False) -> dict:
    """Convert and write; returns the `source` record stored in meta.json."""
    checkpoint, out = Path(checkpoint), Path(out)
    # Before reading the checkpoint (seconds for the real one); store.save checks again before its rename.
    check_output(out, overwrite=overwrite, owner=store.owner(store.BACKBONE), inputs=[("--checkpoint", checkpoint)],
                 flag="--out")
    try:
        sd, layout, dropped = checkpoint_reader.read(checkpoint)
    except checkpoint_reader.CheckpointError as e:
        raise ConversionError(str(e)) from None
    params, config, depth = select(sd, blocks)
    source = {
        "file": checkpoint.name,
        "sha256": checkpoint_reader.sha256(checkpoint),
        "layout": layout,
        "source_depth": depth,
        "dropped_keys": dropped,
    }
    vit.save(out, params, config, source, overwrite=overwrite)
    return source | {"depth": config.depth, "param_count": vit.param_count(params)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m convert.dino_to_flax", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, type=Path, help="DINO/timm ViT-S/8 .pth file")
    parser.add_argument("--out", required=True, type=Path, help="output directory (orbax params + meta.json)")
    parser.add_argument("--blocks", type=int, default=None, help="keep the first N blocks (default: all)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = parser.parse_args(argv)
    try:
        info = convert(args.checkpoint, args.out, args.blocks, args.overwrite)
    except (ConversionError, OutputRefused) as e:  # store.OutputRefused is an OutputRefused too
        print(f"dino_to_flax: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except OSError as e:
        print(f"dino_to_flax: error: cannot write {args.out}: {e.strerror or e}", file=sys.stderr)
        return 1
    dropped = f", dropped {len(info['dropped_keys'])} non-backbone keys" if info["dropped_keys"] else ""
    print(
        f"wrote {args.out}: {info['depth']} of {info['source_depth']} blocks, {info['param_count']:,} parameters, "
        f"from {info['file']} ({info['layout']}, sha256 {info['sha256'][:12]}){dropped}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
