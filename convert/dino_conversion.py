"""A DINO ViT-S/8 or ResNet-50 PyTorch checkpoint as a vitjax backbone directory: the checks and the conversion
behind `python -m convert.dino_to_flax` (its docstring says what is accepted and how the output is written)."""

from __future__ import annotations

import contextlib
from pathlib import Path

import jax

from convert import checkpoint_reader, dino_names, resnet_names
from vitjax import param_tree, resnet, store, vit
from vitjax.atomic_dir import check_output


class ConversionError(ValueError):
    pass


def select(sd: dict, blocks: int | None) -> tuple[dict, vit.ViTConfig, int]:
    """Validate a DINO-named dict of tensors (checkpoint_reader.load) against ViT-S/8, then read its values and
    keep `blocks` blocks: (params, config, source depth)."""
    depth = checkpoint_reader.source_depth(sd)
    if depth == 0:
        raise ConversionError("no transformer blocks (blocks.<i>.*) in the checkpoint: not a ViT state_dict")
    if depth > 12:
        raise ConversionError(f"the checkpoint has {depth} blocks; ViT-S/8 has at most 12")
    found = {k: tuple(v.shape) for k, v in sd.items()}
    report = param_tree.mismatch_report(found, dino_names.dino_shapes(vit.ViTConfig(depth=depth)))
    if report:
        raise ConversionError(f"not a DINO ViT-S/8 ({depth} blocks) state_dict: {report}")
    n = depth if blocks is None else blocks
    if not 1 <= n <= depth:
        raise ConversionError(f"--blocks {n} is outside 1..{depth} (the checkpoint has {depth} blocks)")
    config = vit.ViTConfig(depth=n)
    return dino_names.from_dino(checkpoint_reader.to_numpy(sd), config), config, depth


ARCHS = ("auto", "vit", *resnet.ARCHS)


def select_resnet(sd: dict, arch: str, seed: int = 0) -> tuple[dict, resnet.ResNetConfig, list[str]]:
    """Validate a torchvision-named dict of tensors (checkpoint_reader.load) against a whole ResNet-50, then read
    its values and keep the cut: (variables, config, names of the layers initialised here rather than read)."""
    found = {k: tuple(v.shape) for k, v in sd.items()}
    report = param_tree.mismatch_report(found, resnet_names.resnet50_shapes())
    if report:
        raise ConversionError(f"not a DINO ResNet-50 state_dict: {report}")
    sd = checkpoint_reader.to_numpy(sd)  # finite values
    negative = [f"{k} (min {sd[k].min():.3g})" for k in sorted(sd) if k.endswith(".running_var") and sd[k].min() < 0]
    if negative:  # a variance below 0 (below -eps: NaN features) is no trained BatchNorm's
        raise ConversionError(f"BatchNorm running variances must be >= 0: {checkpoint_reader.listing(negative)}")
    config = resnet.ResNetConfig(arch)
    fresh = resnet_names.to_torchvision(jax.device_get(resnet.init(jax.random.key(seed), config)))
    new = sorted({k.split(".")[0] for k in fresh} - {k.split(".")[0] for k in sd})  # cnn32: upsample, refine
    merged = {k: v for k, v in fresh.items() if k.split(".")[0] in new} | sd
    return resnet_names.from_torchvision(merged, config), config, new


@contextlib.contextmanager
def _naming(checkpoint: Path):
    """A refusal of the checkpoint's contents, prefixed with the file it is about."""
    try:
        yield
    except (ConversionError, checkpoint_reader.CheckpointError) as e:
        raise ConversionError(f"{checkpoint}: {e}") from None


def convert(checkpoint, out, blocks: int | None = None, overwrite: bool = False, arch: str = "auto",
            seed: int = 0) -> dict:
    """Convert and write; returns the `source` record stored in meta.json."""
    checkpoint, out = Path(checkpoint), Path(out)
    # Before reading the checkpoint (seconds for the real one); store.save checks again before its rename.
    check_output(out, overwrite=overwrite, owner=store.owner(store.BACKBONE), inputs=[("--checkpoint", checkpoint)],
                 flag="--out")
    try:
        sd, layout, dropped = checkpoint_reader.load(checkpoint)  # tensors; values are read after the shape check
    except checkpoint_reader.CheckpointError as e:  # its message names the file
        raise ConversionError(str(e)) from None
    kind = checkpoint_reader.family(sd)
    wanted = "resnet" if arch in resnet.ARCHS else arch
    if kind is None and wanted == "resnet":
        raise ConversionError(f"{checkpoint}: no bottleneck blocks (layer1.0.*): not a ResNet-50 state_dict")
    if kind is not None and wanted != "auto" and wanted != kind:
        what = "a DINO ViT (blocks.<i>.*)" if kind == "vit" else "a ResNet-50 (layer1.0.*)"
        raise ConversionError(f"--arch {arch} needs a {'ResNet-50' if wanted == 'resnet' else 'ViT'} checkpoint; "
                              f"{checkpoint.name} is {what}")
    if kind == "resnet":
        if arch == "auto":
            raise ConversionError(f"{checkpoint.name} is a ResNet-50: choose the cut with --arch cnn24 or --arch cnn32")
        if blocks is not None:
            raise ConversionError("--blocks cuts a ViT; a ResNet-50 is cut by --arch cnn24|cnn32")
        with _naming(checkpoint):
            variables, config, initialised = select_resnet(sd, arch, seed)
        source = {"file": checkpoint.name, "sha256": checkpoint_reader.sha256(checkpoint), "layout": layout,
                  "dropped_keys": dropped, "initialised": initialised, "seed": seed}
        resnet.save(out, variables, config, source, overwrite=overwrite)
        return source | {"arch": config.arch, "param_count": resnet.param_count(variables)}
    with _naming(checkpoint):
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
