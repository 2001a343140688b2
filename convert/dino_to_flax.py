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

import jax

from convert import checkpoint_reader, dino_names, resnet_names
from vitjax import param_tree, resnet, store, vit
from vitjax.atomic_dir import OutputRefused, check_output
from cli.exit_codes import EXIT_REFUSED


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


ARCHS = ("auto", "vit", *resnet.ARCHS)


def select_resnet(sd: dict, arch: str, seed: int = 0) -> tuple[dict, resnet.ResNetConfig, list[str]]:
    """Validate a torchvision-named dict against a whole ResNet-50 and keep the cut: (variables, config, names of
    the layers initialised here rather than read)."""
    found = {k: v.shape for k, v in sd.items()}
    report = param_tree.mismatch_report(found, resnet_names.resnet50_shapes())
    if report:
        raise ConversionError(f"not a DINO ResNet-50 state_dict: {report}")
    config = resnet.ResNetConfig(arch)
    fresh = resnet_names.to_torchvision(jax.device_get(resnet.init(jax.random.key(seed), config)))
    new = sorted({k.split(".")[0] for k in fresh} - {k.split(".")[0] for k in sd})  # cnn32: upsample, refine
    merged = {k: v for k, v in fresh.items() if k.split(".")[0] in new} | sd
    return resnet_names.from_torchvision(merged, config), config, new


def convert(checkpoint, out, blocks: int | None = None, overwrite: bool = False, arch: str = "auto",
            seed: int = 0) -> dict:
    """Convert and write; returns the `source` record stored in meta.json."""
    checkpoint, out = Path(checkpoint), Path(out)
    # Before reading the checkpoint (seconds for the real one); store.save checks again before its rename.
    check_output(out, overwrite=overwrite, owner=store.owner(store.BACKBONE), inputs=[("--checkpoint", checkpoint)],
                 flag="--out")
    try:
        sd, layout, dropped = checkpoint_reader.read(checkpoint)
    except checkpoint_reader.CheckpointError as e:
        raise ConversionError(str(e)) from None
    kind = checkpoint_reader.family(sd)
    wanted = "resnet" if arch in resnet.ARCHS else arch
    if kind is None and wanted == "resnet":
        raise ConversionError("no bottleneck blocks (layer1.0.*) in the checkpoint: not a ResNet-50 state_dict")
    if kind is not None and wanted != "auto" and wanted != kind:
        what = "a DINO ViT (blocks.<i>.*)" if kind == "vit" else "a ResNet-50 (layer1.0.*)"
        raise ConversionError(f"--arch {arch} needs a {'ResNet-50' if wanted == 'resnet' else 'ViT'} checkpoint; "
                              f"{checkpoint.name} is {what}")
    if kind == "resnet":
        if arch == "auto":
            raise ConversionError(f"{checkpoint.name} is a ResNet-50: choose the cut with --arch cnn24 or --arch cnn32")
        if blocks is not None:
            raise ConversionError("--blocks cuts a ViT; a ResNet-50 is cut by --arch cnn24|cnn32")
        variables, config, initialised = select_resnet(sd, arch, seed)
        source = {"file": checkpoint.name, "sha256": checkpoint_reader.sha256(checkpoint), "layout": layout,
                  "dropped_keys": dropped, "initialised": initialised, "seed": seed}
        resnet.save(out, variables, config, source, overwrite=overwrite)
        return source | {"arch": config.arch, "param_count": resnet.param_count(variables)}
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
