"""One jitted DINO step (main_dino.py train_one_epoch): the student's AdamW update, the teacher's EMA and the centre.

    state = {"student": {"backbone": <vit params>, "head": <DINO head params>},
             "teacher": the same tree, "center": (1, out_dim), "opt": {"body": ..., "last": ...}}
    crops: global uint8 (B, 2, G, G, 3), local uint8 (B, L, l, l, 3) (L may be 0); normalised on the device
    hyper: {"lr", "weight_decay", "momentum", "teacher_temp": float32 scalars, "freeze_last_layer": bool,
            "key": the step's drop-path key} (train/pretrain/schedules.py Schedules.at(it))

With `patch_loss_weight` > 0 it is iBOT's step (bytedance/ibot main_ibot.py, the shared-head ViT-S recipe):
the student sees its global crops with the masked patches' embeddings replaced by its `masked_embed` (1, dim)
(a student-only tensor: iBOT's teacher has none, and the EMA skips it), the head runs on every token of the
global crops of both networks, and the loss adds patch_loss_weight * train/pretrain/patch_loss.py's term, with its own
centre "center_patch" (1, 1, out_dim). `masks` (B, 2, gh, gw) bool come with the crops (train/pretrain/patch_masks.py).

In the order DINO does it: teacher forward on the 2 global crops, student forward on all crops (the global ones and
the local ones as two backbone calls, one per resolution, like MultiCropWrapper), the loss against the old
centre; gradients clipped per parameter tensor (utils.clip_gradients: g * clip / (||g|| + 1e-6) where that
factor is < 1); during the first `freeze_last_layer` epochs the head's last layer gets no gradient
(utils.cancel_gradients_last_layer sets it to None, so torch's AdamW neither moves it, nor decays it, nor counts
the step in its moments: the last layer has its own AdamW state here, left as it was while frozen); AdamW
(torch's defaults: betas 0.9/0.999, eps 1e-8) with the step's lr on everything and its weight decay on
tensors with >= 2 dims only (utils.get_params_groups: no decay on biases and norms); with `norm_last_layer` the
last layer's weight_g is not trained at all. Then teacher = m * teacher + (1 - m) * student over every tensor, and
the centre update.

Multi-device: `train.steps.Placement` shards the crops' batch axis over all devices and replicates the state; jit
inserts the all-reduces (gradients, the centre's batch mean), so the step equals the single-device one.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from train.pretrain import dino_loss
from train.pretrain import patch_loss
from train.steps import decay_mask
from vitjax import dino_head, drop_path, execution as execution_lib, preprocess, vit
from vitjax.execution import Execution

CLIP_EPS = 1e-6  # utils.clip_gradients: clip / (norm + 1e-6)
ADAM = {"b1": 0.9, "b2": 0.999, "eps": 1e-8}  # torch.optim.AdamW's defaults, which DINO keeps
LAST_LAYER = "last_layer"
MASKED_EMBED = "masked_embed"  # iBOT's student-only mask embedding, (1, dim) like its nn.Parameter


@dataclasses.dataclass(frozen=True)
class DinoModel:
    """What the student and teacher are: backbone, head, and the student's stochastic depth."""

    vit: vit.ViTConfig
    head: dino_head.DINOHeadConfig
    drop_path_rate: float = 0.1  # main_dino.py --drop_path_rate
    patch_loss_weight: float = 0.0  # iBOT's lambda2 (1.0 there); 0: DINO, no masks, no patch tokens through the head


def init_params(key, model: DinoModel, backbone=None) -> dict:
    """{"backbone", "head"}: a random backbone (vit.init) unless one is given, and a fresh DINO head; with the patch
    loss also "masked_embed", zeros as iBOT initialises it."""
    k_vit, k_head = jax.random.split(key)
    backbone = vit.init(k_vit, model.vit) if backbone is None else backbone
    params = {"backbone": backbone, "head": dino_head.init(k_head, model.head)}
    if model.patch_loss_weight:
        params[MASKED_EMBED] = jnp.zeros((1, model.vit.dim), jnp.float32)
    return params


def split_last(tree):
    """(body, last): the student tree without the head's last layer, and the last layer alone."""
    head = dict(tree["head"])
    last = head.pop(LAST_LAYER)
    return {**tree, "head": head}, last


def join_last(body, last):
    return {**body, "head": {**body["head"], LAST_LAYER: last}}


def networks(tree) -> dict:
    """{"backbone", "head"} of a student or teacher tree: what DINO's checkpoints hold (no masked_embed)."""
    return {"backbone": tree["backbone"], "head": tree["head"]}


def _trainable_last(last, model: DinoModel):
    """The last layer's trained tensors: weight_g only without norm_last_layer."""
    return {k: v for k, v in last.items() if k != "weight_g" or not model.head.norm_last_layer}


def _adamw(params):
    # lr and weight decay change every step: injected, and set in the state before each update
    return optax.inject_hyperparams(optax.adamw)(learning_rate=0.0, weight_decay=0.0, mask=decay_mask(params), **ADAM)


def optimizers(params, model: DinoModel):
    """(body tx, last-layer tx) for a student param tree."""
    body, last = split_last(params)
    return _adamw(body), _adamw(_trainable_last(last, model))


def init_state(params, model: DinoModel) -> dict:
    """The state of step 0: teacher = student (DINO loads the student's state_dict into it), centres zero."""
    tx_body, tx_last = optimizers(params, model)
    body, last = split_last(params)
    state = {"student": params, "teacher": jax.tree.map(jnp.array, networks(params)),
             "center": jnp.zeros((1, model.head.out_dim), jnp.float32),
             "opt": {"body": tx_body.init(body), "last": tx_last.init(_trainable_last(last, model))}}
    if model.patch_loss_weight:
        state["center_patch"] = jnp.zeros((1, 1, model.head.out_dim), jnp.float32)
    return state


def clip_gradients(grads, clip: float):
    """utils.clip_gradients: every tensor's gradient scaled to norm `clip` where its norm exceeds it."""
    def clip_one(g):
        coef = clip / (jnp.sqrt(jnp.sum(g * g)) + CLIP_EPS)
        return jnp.where(coef < 1, g * coef, g)

    return jax.tree.map(clip_one, grads)


def _cls(tokens):
    return tokens[:, 0]  # (B, dim): the CLS token after the final norm, DINO's backbone output


def _crop_major(crops):
    """(B, n, S, S, 3) uint8 -> (n * B, S, S, 3) normalised float32, crop 0 of every image first."""
    b, n = crops.shape[:2]
    x = jnp.swapaxes(crops, 0, 1).reshape(n * b, *crops.shape[2:])
    return preprocess.normalize_uint8(x)


def student_forward(params, global_x, local_x, key, model: DinoModel, execution: Execution, masks=None):
    """(n_crops * B, out_dim) head outputs: the backbone once per resolution, then the head on all CLS tokens.
    With `masks` (2B, N): (CLS outputs, (2B, N, out_dim) the head on the masked global crops' patch tokens)."""
    net = vit.VisionTransformer(model.vit, execution, drop_path_rate=model.drop_path_rate)
    k_global, k_local = jax.random.split(key)
    mask_args = {} if masks is None else {"patch_mask": masks, "mask_embed": params[MASKED_EMBED]}
    global_tokens = net.apply({"params": params["backbone"]}, global_x, rngs={drop_path.RNG: k_global}, **mask_args)
    local_cls = None
    if local_x is not None:
        local_cls = _cls(net.apply({"params": params["backbone"]}, local_x, rngs={drop_path.RNG: k_local}))
    if masks is None:
        feats = [_cls(global_tokens)] + ([] if local_cls is None else [local_cls])
        return dino_head.apply(params["head"], jnp.concatenate(feats), model.head, execution=execution)
    out = dino_head.apply(params["head"], global_tokens, model.head, execution=execution)  # (2B, 1 + N, K)
    cls_out = out[:, 0]
    if local_cls is not None:
        cls_out = jnp.concatenate([cls_out, dino_head.apply(params["head"], local_cls, model.head,
                                                            execution=execution)])
    return cls_out, out[:, 1:]


def teacher_forward(params, global_x, model: DinoModel, execution: Execution, patches: bool = False):
    """(2B, out_dim): the teacher (no drop path) on the global crops; with `patches` (CLS outputs, (2B, N,
    out_dim) patch outputs)."""
    tokens = vit.VisionTransformer(model.vit, execution).apply({"params": params["backbone"]}, global_x)
    if not patches:
        return dino_head.apply(params["head"], _cls(tokens), model.head, execution=execution)
    out = dino_head.apply(params["head"], tokens, model.head, execution=execution)  # (2B, 1 + N, K)
    return out[:, 0], out[:, 1:]


def _with_hyper(opt_state, lr, wd):
    return opt_state._replace(hyperparams={**opt_state.hyperparams, "learning_rate": lr, "weight_decay": wd})


def _crop_major_masks(masks):
    """(B, 2, gh, gw) bool -> (2B, gh * gw), in _crop_major's order."""
    b, n = masks.shape[:2]
    return jnp.swapaxes(masks, 0, 1).reshape(n * b, -1)


def _dino_step(state, global_crops, local_crops, hyper, masks=None, *, model: DinoModel, execution: Execution,
               clip_grad: float):
    global_x = _crop_major(global_crops)  # (2B, G, G, 3)
    local_x = _crop_major(local_crops) if local_crops.shape[1] else None  # (L * B, l, l, 3)
    n_crops = dino_loss.N_GLOBAL + local_crops.shape[1]
    ibot = bool(model.patch_loss_weight)
    if ibot != (masks is not None):
        raise ValueError("masks are given exactly when the model has a patch loss")
    if ibot:
        masks = _crop_major_masks(masks)  # (2B, N)
        teacher_out, teacher_patch = teacher_forward(state["teacher"], global_x, model, execution, patches=True)
    else:
        teacher_out = teacher_forward(state["teacher"], global_x, model, execution)  # (2B, K)

    def loss_fn(student):
        out = student_forward(student, global_x, local_x, hyper["key"], model, execution, masks)
        if not ibot:
            loss = dino_loss.dino_loss(out, teacher_out, state["center"], hyper["teacher_temp"], n_crops)
            return loss, {}
        cls_out, patch_out = out
        cls = dino_loss.dino_loss(cls_out, teacher_out, state["center"], hyper["teacher_temp"], n_crops)
        patch = patch_loss.patch_loss(patch_out, teacher_patch, state["center_patch"], hyper["teacher_temp"], masks)
        return cls + model.patch_loss_weight * patch, {"cls_loss": cls, "patch_loss": patch}

    (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["student"])
    if clip_grad:
        grads = clip_gradients(grads, clip_grad)
    tx_body, tx_last = optimizers(state["student"], model)
    lr, wd = hyper["lr"], hyper["weight_decay"]
    body_p, last_p = split_last(state["student"])
    body_g, last_g = split_last(grads)
    body_u, opt_body = tx_body.update(body_g, _with_hyper(state["opt"]["body"], lr, wd), body_p)
    last_train = _trainable_last(last_p, model)
    last_u, opt_last = tx_last.update(_trainable_last(last_g, model), _with_hyper(state["opt"]["last"], lr, wd),
                                      last_train)
    frozen = hyper["freeze_last_layer"]
    last_u = jax.tree.map(lambda u: jnp.where(frozen, jnp.zeros_like(u), u), last_u)
    opt_last = jax.tree.map(lambda old, new: jnp.where(frozen, old, new), state["opt"]["last"], opt_last)
    new_last = {**last_p, **optax.apply_updates(last_train, last_u)}  # weight_g kept when not trained
    student = join_last(optax.apply_updates(body_p, body_u), new_last)
    m = hyper["momentum"]
    teacher = jax.tree.map(lambda t, s: t * m + s * (1 - m), state["teacher"], networks(student))
    center = dino_loss.update_center(state["center"], teacher_out)
    new_state = {"student": student, "teacher": teacher, "center": center, "opt": {"body": opt_body, "last": opt_last}}
    if ibot:
        new_state["center_patch"] = patch_loss.update_patch_center(state["center_patch"], teacher_patch)
    return new_state, {"loss": loss, **parts}


def make_dino_step(model: DinoModel, *, clip_grad: float = 3.0, execution: Execution | None = None):
    """The jitted step(state, global_crops, local_crops, hyper, masks=None) -> (state, {"loss"} and, with the patch
    loss, "cls_loss" and "patch_loss"); the state is donated."""
    step = functools.partial(_dino_step, model=model, execution=execution_lib.resolve(execution),
                             clip_grad=clip_grad)
    return jax.jit(step, donate_argnums=0)


def hyper_arrays(values: dict, key) -> dict:
    """Schedules.at(it) -> the step's `hyper` argument: float32 scalars (one compiled step for every value)."""
    out = {k: np.float32(values[k]) for k in ("lr", "weight_decay", "momentum", "teacher_temp")}
    return out | {"freeze_last_layer": np.bool_(values["freeze_last_layer"]), "key": key}

