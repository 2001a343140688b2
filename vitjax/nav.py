"""One compiled function per camera frame: resize, normalise, ViT, head, class map, controller.

    import vitjax
    from vitjax import nav
    pilot = nav.pilot(vitjax.load("runs/cpu"), task="lane", resolution=240)
    phi = nav.initial_state(pilot)
    for frame in camera:                       # (480, 640, 3) uint8 RGB
        phi, out = nav.step(pilot, frame, phi)  # out["v"], out["omega"]: the wheel command

`segment_and_steer(params, frame, phi, config)` is the pure function; everything static (resolution, task,
class weights, gains, controller form, model architecture, execution) is in the hashable `NavConfig`, so `step`
compiles once per camera shape and never leaves the device inside a frame. See vitjax/controller.py for the
controller and its sign convention (positive omega turns left).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vitjax import backbones, controller, host_memory, image_resize, preprocess, segmenter, vit
from vitjax.execution import DEFAULT, Execution
from vitjax.resolution import check_resolution


@dataclasses.dataclass(frozen=True)
class NavConfig:
    model: segmenter.SegmenterConfig
    controller: controller.ControllerConfig
    resolution: int  # square network input R; the class map is (R/8, R/8)
    execution: Execution = DEFAULT  # how the model runs (bf16, precision, attention blocking)

    def __post_init__(self):
        check_resolution(self.resolution, patch=backbones.granularity(self.model.backbone))


@dataclasses.dataclass(frozen=True)
class Pilot:
    """What `step` takes as its `params`: arrays {"model": the model's params, "pos_embed": the backbone's
    position embedding resized to the pilot's resolution once, (1, 1 + (R/8)^2, 384), or None for a CNN backbone}
    plus the static config."""

    params: dict
    config: NavConfig


def pilot(model: segmenter.Segmenter, task: str = "lane", resolution: int | None = None,
          compute_dtype: str | None = None, attention: str | None = None, **controller_args) -> Pilot:
    """A Pilot from a loaded model (vitjax.load), run with the model's `execution`; resolution defaults to the
    model's training resolution; compute_dtype="bfloat16" runs the matmuls in bf16 with f32 accumulation
    (vitjax/matmul.py), attention="ffi" the fused C++ attention kernel (vitjax/kernels/), each overriding the
    model's execution. Calls host_memory.reuse_freed_memory(): a frame's temporaries stay in the heap for the next.
    """
    host_memory.reuse_freed_memory()
    cfg = controller.ControllerConfig(task=task, **controller_args)
    ex = model.execution if compute_dtype is None else model.execution.replace(compute_dtype=compute_dtype)
    ex = ex if attention is None else ex.replace(attention=attention)
    config = NavConfig(model.config, cfg, model.resolution if resolution is None else resolution, ex)
    g = config.resolution // backbones.stride(model.config.backbone)
    pos = backbones.pos_embed_for(model.params, (g, g), model.config.backbone)  # None for a CNN
    params = model.params
    if ex.compute_dtype is not None:  # the kernels cast once, not on every frame
        params = {k: vit.cast_kernels(v, ex.compute_dtype) for k, v in params.items()}
    return Pilot({"model": params, "pos_embed": pos}, config)


def initial_state(pilot: Pilot | None = None):
    """The controller state of a new episode for `pilot`'s controller (vitjax/controller.initial_state): () 0 for
    the authors' forms (the integrating form's steering state), a vector for the ground form; no pilot: ()."""
    return controller.initial_state(None if pilot is None else pilot.config.controller)


def with_elapsed(pilot: Pilot, phi, seconds: float):
    """phi with the time the previous command has acted before the next frame (controller.with_elapsed): a loop
    that holds a command longer than a period says so here before its next `step`."""
    return controller.with_elapsed(phi, seconds, pilot.config.controller)


def frame_problem(frame) -> str | None:
    """Why `frame` is not what a camera gives, (H, W, 3) uint8 RGB; None if it is. Reads only shape and dtype."""
    shape = getattr(frame, "shape", None)
    if shape is None or len(shape) != 3 or shape[-1] != 3 or 0 in tuple(shape):
        return f"frame of shape {None if shape is None else tuple(shape)} is not (H, W, 3)"
    if frame.dtype != jnp.uint8:
        return f"frame dtype {frame.dtype} is not uint8"
    return None


def check_frame(frame) -> None:
    """TypeError unless `frame` is (H, W, 3) uint8 RGB. A float frame is refused rather than guessed at (in [0, 1]
    or 0..255? NaNs?); checked on shapes and dtypes, so under jit it costs nothing per frame."""
    problem = frame_problem(frame)
    if problem:
        raise TypeError(f"nav.step takes a camera frame, (H, W, 3) uint8 RGB: {problem}")


def segment_and_steer(params, frame, phi, config: NavConfig):
    """frame (H, W, 3) uint8 RGB at camera resolution, phi () float32 -> (phi_next, out); params as in `Pilot`.
    Any other frame (float, grey, batched, RGBA) raises TypeError when the function is traced.

    out: class_map (R/8, R/8) int32, left/right weighted masks, left_energy, right_energy, steer, v, omega,
    hand_pixels (see controller.steer)."""
    check_frame(frame)
    r = config.resolution
    resized = image_resize.resize_linear(frame, (r, r))  # (R, R, 3) uint8, as cv2 INTER_LINEAR
    images = preprocess.normalize_uint8(resized)[None]  # (1, R, R, 3)
    class_map = segmenter.predict(params["model"], images, config.model, execution=config.execution,
                                  pos_embed=params["pos_embed"])[0]  # (R/8, R/8)
    phi_next, out = controller.steer(class_map, phi, config.controller,
                                     aspect=frame.shape[1] / frame.shape[0])  # the ground form projects
    out["class_map"] = class_map
    return phi_next, out


_compiled = jax.jit(segment_and_steer, static_argnums=3)


def step(params, frame, phi):
    """The robot loop's entry point: `params` is a Pilot (or a loaded model: lane task at its resolution)."""
    check_frame(frame)  # before jit converts it (a float64 frame would be reported as float32)
    p = params if isinstance(params, Pilot) else pilot(params)
    return _compiled(p.params, frame, phi, p.config)


def compiled_cache_size() -> int:
    """How many variants of the per-frame function have been compiled (1 in a steady robot loop)."""
    return _compiled._cache_size()
