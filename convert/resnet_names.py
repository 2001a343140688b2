"""torchvision ResNet-50 state_dict names <-> vitjax.resnet names: a rename and a transpose, nothing else.

DINO's ResNet-50 checkpoint is a torchvision resnet50 state_dict without the classifier. Every vitjax name comes
from the module (`vitjax.resnet.variable_shapes`); the torch name and layout follow from the rule that matches
its collection and suffix:

    params       <x>.kernel  <- <x>.weight   conv (O, I, kh, kw) -> (kh, kw, I, O); `upsample` (ConvTranspose2d,
                                             weight (I, O, 1, 1)) -> (1, 1, I, O)
    params       <x>.scale   <- <x>.weight   BatchNorm
    params       <x>.bias    <- <x>.bias
    batch_stats  <x>.mean    <- <x>.running_mean
    batch_stats  <x>.var     <- <x>.running_var
    (torch's <bn>.num_batches_tracked counters have no counterpart: checkpoint_reader drops them)
"""

from __future__ import annotations

import numpy as np

from vitjax import param_tree, resnet

OIHW_TO_HWIO, IOHW_TO_HWIO = (2, 3, 1, 0), (2, 3, 0, 1)
# (collection, vitjax suffix, torch suffix, axes that take the torch array to the vitjax layout). First match wins.
NAME_TABLE = (
    ("params", "upsample.kernel", "upsample.weight", IOHW_TO_HWIO),
    ("params", ".kernel", ".weight", OIHW_TO_HWIO),
    ("params", ".scale", ".weight", None),
    ("params", ".bias", ".bias", None),
    ("batch_stats", ".mean", ".running_mean", None),
    ("batch_stats", ".var", ".running_var", None),
)


def _rule(collection: str, ours: str):
    for coll, our_suffix, torch_suffix, axes in NAME_TABLE:
        if coll == collection and ours.endswith(our_suffix):
            return ours[: len(ours) - len(our_suffix)] + torch_suffix, axes
    raise KeyError(f"no conversion rule for {collection} {ours}")


def _torch_shape(shape, axes):
    return tuple(shape[i] for i in np.argsort(axes)) if axes else tuple(shape)


def resnet50_shapes() -> dict[str, tuple[int, ...]]:
    """{torch name: shape} of a whole torchvision ResNet-50 backbone (conv1 ... layer4, no fc): what a DINO
    ResNet-50 file must hold, checked before any of it is used."""
    out = {"conv1.weight": (64, 3, 7, 7)}

    def bn(name, c):
        out.update({f"{name}.{k}": (c,) for k in ("weight", "bias", "running_mean", "running_var")})

    bn("bn1", resnet.STEM_CHANNELS)
    cin = resnet.STEM_CHANNELS
    for layer, width, _, blocks in resnet.RESNET50_LAYERS:
        wide = width * resnet.EXPANSION
        for i in range(blocks):
            p = f"{layer}.{i}"
            out[f"{p}.conv1.weight"] = (width, cin if i == 0 else wide, 1, 1)
            out[f"{p}.conv2.weight"] = (width, width, 3, 3)
            out[f"{p}.conv3.weight"] = (wide, width, 1, 1)
            for j, c in ((1, width), (2, width), (3, wide)):
                bn(f"{p}.bn{j}", c)
            if i == 0:
                out[f"{p}.downsample.0.weight"] = (wide, cin, 1, 1)
                bn(f"{p}.downsample.1", wide)
        cin = wide
    return out


def torch_names(config: resnet.ResNetConfig, collection: str | None = None) -> dict[str, str]:
    """{vitjax "collection/name": torch name} of the cut (one collection, or both)."""
    shapes = resnet.variable_shapes(config)
    return {f"{coll}/{ours}": _rule(coll, ours)[0] for coll in shapes if collection in (None, coll)
            for ours in param_tree.flatten(shapes[coll])}


def from_torchvision(state_dict: dict[str, np.ndarray], config: resnet.ResNetConfig) -> dict:
    """{"params": ..., "batch_stats": ...} of the cut from a torchvision-named flat dict holding (at least) the
    cut's backbone keys. cnn32's `upsample` and `refine` are not in a ResNet-50 file: they must be given too."""
    out = {}
    for coll, tree in resnet.variable_shapes(config).items():
        flat = {}
        for ours, shape in param_tree.flatten(tree).items():
            name, axes = _rule(coll, ours)
            value = np.asarray(state_dict[name], np.float32)
            value = np.ascontiguousarray(value.transpose(axes)) if axes else value
            assert value.shape == tuple(shape), (ours, value.shape, shape)
            flat[ours] = value
        out[coll] = param_tree.unflatten(flat)
    return out


def to_torchvision(variables: dict) -> dict[str, np.ndarray]:
    """The inverse of `from_torchvision`: a flat torchvision-named dict of float32 numpy arrays."""
    out = {}
    for coll, tree in variables.items():
        for ours, value in param_tree.flatten(tree).items():
            name, axes = _rule(coll, ours)
            value = np.asarray(value, np.float32)
            out[name] = np.ascontiguousarray(value.transpose(np.argsort(axes))) if axes else value
    return out


def torch_shapes(config: resnet.ResNetConfig) -> dict[str, tuple[int, ...]]:
    """{torch name: shape} of the cut (cnn32 includes its `upsample` and `refine`, which DINO's file lacks)."""
    out = {}
    for coll, tree in resnet.variable_shapes(config).items():
        for ours, shape in param_tree.flatten(tree).items():
            name, axes = _rule(coll, ours)
            out[name] = _torch_shape(shape, axes)
    return out
