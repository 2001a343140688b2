"""Optimisers, the jitted train step over {"params", "opt"}, the eval step, and data-parallel placement.

    params = {"backbone": <backbone params>, "head": <head params>}   (vitjax.segmenter; a ResNet backbone
             adds "batch_stats", its BatchNorm running statistics)
    state  = {"params": params, "opt": optax state}

Phases (the authors' training recipe):
    head      Adam(1e-3) on the head; the backbone is frozen twice over: `optax.transforms.selective_transform`
              gives it zero updates, and `stop_gradient` in the loss means no backbone gradient is computed
              (XLA drops the backbone's backward pass: the step costs one forward + the head's backward).
    finetune  AdamW(1e-4, weight_decay 0.01 = torch.optim.AdamW's default) on everything, decaying only >=2-D
              arrays (DINO's rule: no decay on biases and other 1-D params); a fresh optimiser state.
BatchNorm (ResNet backbones) keeps its running statistics in both phases: they are frozen like the backbone in
the head phase, and in finetune too, where only BatchNorm's scale and bias train (eval-mode BatchNorm, as
detectron2's FrozenBatchNorm). Why: the recipe's batch is one frame, so batch statistics would be one image's
statistics, jumping from step to step and differing from what the robot's single-frame inference sees; the
statistics the backbone came with (DINO's ImageNet ones) stay what every forward normalises with, in training,
evaluation and on the robot alike.
Loss: NLL of the per-patch log-softmax, mean over every patch of the batch whose label is not -1
(torch.nn.NLLLoss(ignore_index=-1)).

With more than one device, `Placement` shards the batch over a ("data",) mesh and replicates the state; jit
inserts the gradient all-reduce. The result equals the single-device one (tests/test_train_steps.py). With several
processes (train/distributed.py) the mesh spans every process's devices: each process prepares only `rows` of a
global training batch (`local_batch` assembles the global array from them), while evaluation batches, small, are
prepared whole by every process (`batch`); tests/test_multiprocess.py checks 2 processes x 2 devices against 1 x 4.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import NamedSharding, PartitionSpec as P

from vitjax import execution as execution_lib
from vitjax import backbones, segmenter
from vitjax.execution import DEFAULT, Execution

PHASES = ("head", "finetune")
LR = {"head": 1e-3, "finetune": 1e-4}
WEIGHT_DECAY = 0.01


def decay_mask(params):
    """True for leaves that get weight decay: DINO's `get_params_groups` rule, every array with >= 2 dims
    (kernels, cls_token, pos_embed); biases and LayerNorm scales (1-D) are not decayed."""
    return jax.tree.map(lambda x: np.ndim(x) >= 2, params)


def _frozen(params, trained: tuple[str, ...]) -> dict:
    """The freeze mask: True on every leaf of the top-level entries not in `trained`."""
    return {k: jax.tree.map(lambda _: k not in trained, v) for k, v in params.items()}


def optimizer(phase: str, params, lr: float | None = None) -> optax.GradientTransformation:
    lr = LR[phase] if lr is None else lr
    if phase == "head":
        return optax.transforms.selective_transform(optax.adam(lr), freeze_mask=_frozen(params, ("head",)))
    if phase == "finetune":
        tx = optax.adamw(lr, weight_decay=WEIGHT_DECAY, mask=decay_mask(params))
        if backbones.STATS not in params:
            return tx
        # BatchNorm's running statistics are not parameters: zero updates (and no optimiser moments for them).
        return optax.transforms.selective_transform(tx, freeze_mask=_frozen(params, ("backbone", "head")))
    raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")


def nll(log_probs, labels):
    """log_probs (B, h, w, C), labels (B, h, w) with -1 = ignore -> (sum of NLL, number of labelled patches)."""
    valid = labels >= 0
    picked = jnp.take_along_axis(log_probs, jnp.maximum(labels, 0)[..., None], axis=-1)[..., 0]
    return -jnp.sum(jnp.where(valid, picked, 0.0)), jnp.sum(valid)


def loss_fn(params, images, labels, config: segmenter.SegmenterConfig, freeze_backbone: bool,
            execution: Execution = DEFAULT):
    frozen = (backbones.STATS, "backbone") if freeze_backbone else (backbones.STATS,)
    params = {k: jax.lax.stop_gradient(v) if k in frozen else v for k, v in params.items()}
    total, count = nll(segmenter.log_probs(params, images, config, execution=execution), labels)
    return total / jnp.maximum(count, 1)


def _train_step(state, images, labels, *, config, tx, freeze_backbone, execution):
    """images uint8 (B, R, R, 3), labels int32 (B, R/8, R/8) -> (new state, {"loss": scalar})."""
    loss, grads = jax.value_and_grad(loss_fn)(state["params"], images, labels, config, freeze_backbone, execution)
    updates, opt = tx.update(grads, state["opt"], state["params"])
    return {"params": optax.apply_updates(state["params"], updates), "opt": opt}, {"loss": loss}


def make_train_step(config: segmenter.SegmenterConfig, tx, phase: str, execution: Execution | None = None):
    """The jitted step; the state argument is donated (its buffers are reused for the new state).
    `execution`: how the model runs while training (e.g. bf16 matmuls); default float32."""
    step = functools.partial(_train_step, config=config, tx=tx, freeze_backbone=phase == "head",
                             execution=execution_lib.resolve(execution))
    return jax.jit(step, donate_argnums=0)


def init_state(params, tx):
    return {"params": params, "opt": tx.init(params)}


def _eval_step(params, images, labels, *, config, execution):
    """-> {"cm": (C, C) confusion counts, "nll": summed NLL, "count": labelled patches, "pred": (B, h, w)}."""
    lp = segmenter.log_probs(params, images, config, execution=execution)  # (B, h, w, C)
    total, count = nll(lp, labels)
    c = config.head.num_classes
    pred = jnp.argmax(lp, axis=-1)
    valid = labels >= 0
    flat = jnp.where(valid, labels * c + pred, 0).reshape(-1)
    cm = jnp.bincount(flat, weights=valid.reshape(-1).astype(jnp.int32), length=c * c).reshape(c, c)
    return {"cm": cm, "nll": total, "count": count, "pred": pred.astype(jnp.int32)}


def make_eval_step(config: segmenter.SegmenterConfig, execution: Execution | None = None):
    return jax.jit(functools.partial(_eval_step, config=config, execution=execution_lib.resolve(execution)))


@dataclasses.dataclass
class Placement:
    """Where arrays live: one device, or a ("data",) mesh with the batch sharded and the state replicated."""

    mesh: jax.sharding.Mesh | None

    @classmethod
    def create(cls, batch_size: int, devices=None) -> "Placement":
        devices = jax.devices() if devices is None else devices
        n = len(devices)
        if n > 1 and batch_size % n == 0:
            auto = (jax.sharding.AxisType.Auto,)  # sharding propagated by XLA, not typed in the program
            return cls(jax.make_mesh((n,), ("data",), axis_types=auto, devices=devices))
        return cls(None)

    @property
    def num_devices(self) -> int:
        return 1 if self.mesh is None else self.mesh.size

    @property
    def multiprocess(self) -> bool:
        return self.mesh is not None and jax.process_count() > 1

    def state(self, tree):
        """Replicated on every device. With several processes `tree` must be the same in each (host copies: a
        restored checkpoint sits on one local device)."""
        if self.mesh is None:
            return jax.device_put(tree)
        if self.multiprocess:
            tree = jax.tree.map(np.asarray, tree)
        return jax.device_put(tree, NamedSharding(self.mesh, P()))

    def rows(self, batch_size: int) -> slice:
        """The rows of a global batch of `batch_size` that this process's devices hold (all of them with one)."""
        if not self.multiprocess:
            return slice(0, batch_size)
        held = NamedSharding(self.mesh, P("data")).addressable_devices_indices_map((batch_size,)).values()
        start, stop = min(i[0].start for i in held), max(i[0].stop for i in held)
        if stop - start != batch_size * jax.local_device_count() // self.mesh.size:
            raise ValueError(f"this process's devices hold rows that are not contiguous in the mesh ({start}:{stop})")
        return slice(start, stop)

    def local_batch(self, batch_size: int, *arrays):
        """This process's `rows(batch_size)` of each array -> the global batch, sharded over every device."""
        if not self.multiprocess:
            return self.batch(*arrays)
        sharding = NamedSharding(self.mesh, P("data"))
        return tuple(jax.make_array_from_process_local_data(sharding, a, (batch_size, *a.shape[1:]))
                     for a in arrays)

    def batch(self, *arrays):
        """Whole arrays (the same in every process): the leading (batch) axis sharded over the mesh; an eval batch
        not divisible by it stays replicated."""
        if self.mesh is None:
            return tuple(jax.device_put(a) for a in arrays)
        n = self.mesh.size
        spec = lambda a: P("data") if a.shape[0] % n == 0 else P()  # noqa: E731
        if self.multiprocess:  # each process places only the shards of its own devices
            return tuple(jax.make_array_from_callback(a.shape, NamedSharding(self.mesh, spec(a)),
                                                      lambda index, a=a: a[index]) for a in arrays)
        return tuple(jax.device_put(a, NamedSharding(self.mesh, spec(a))) for a in arrays)

    def fetch(self, array) -> np.ndarray:
        """A result on the host, whole (gathered from every process when it is sharded over several)."""
        if self.multiprocess and not array.is_fully_replicated:
            from jax.experimental import multihost_utils
            return np.asarray(multihost_utils.process_allgather(array, tiled=True))
        return np.asarray(array)
