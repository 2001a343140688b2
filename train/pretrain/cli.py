"""Self-supervised DINO pretraining of the ViT-S/8 backbone on unlabelled frames (main_dino.py's recipe, in JAX).

    python -m train.pretrain --frames data/duckietown_sim/train/JPEGImages --init random --preset cpu --out runs/dino_cpu
    python -m train.pretrain --frames sim:600 --init random --preset cpu --out runs/dino_sim        # the simulator
    python -m train.pretrain --frames logs/ --init runs/dino_vits8_3 --out runs/dino_logs     # DINO's own settings
    python -m train.pretrain --out runs/dino_cpu --resume
    python -m train.pretrain --frames data/duckietown_sim/train/JPEGImages --init random --preset cpu --out runs/dino_mp \
        --coordinator 127.0.0.1:29500 --num-processes 2 --process-id 0     # and --process-id 1 beside it
    python -m train.pretrain --frames sim:600 --init random --preset cpu --patch-loss-weight 1 --out runs/ibot_sim
    python -m train.run --data data/duckietown_sim --init runs/dino_cpu/backbone --preset cpu --out runs/ssl

--frames: a folder of images and/or videos, or a video file (train/pretrain/frames.py), or `sim:N`: N unlabelled
simulator rollout frames with domain randomisation, rendered once into --out (train/pretrain/sim_frames.py); frames rendered
by `python -m train.make_dataset sim --out DIR` work too (DIR/train/JPEGImages; no labels are read). --init: `random` or a
backbone directory (e.g. DINO's weights through convert.dino_to_flax, to continue from them). Every setting of
main_dino.py is a flag with its default (train/pretrain/config.py); --preset cpu fits a laptop. One jitted step
(train/pretrain/dino_step.py) updates student, teacher and centre; the batch is sharded over all devices; --bf16 runs the
matmuls in bf16. An epoch is one pass over --epoch-size frames (all by default) in an order and with crops that
depend only on (seed, epoch), so --resume after a kill ends with exactly the weights of an uninterrupted run.
--p-blur-first, --p-blur-second, --p-blur-local: DINO's blur probabilities per view (1.0, 0.1, 0.5).
--patch-loss-weight > 0 adds iBOT's masked patch self-distillation (train/pretrain/patch_loss.py; block masks of
train/pretrain/patch_masks.py on --mask-prob of the global crops): a loss on every patch token, not only on the CLS token.

Outputs in --out: config.json, metrics.jsonl (per epoch: loss, lr, weight decay, teacher temperature and
momentum), curves.json and curves.png, checkpoints/ (the latest epoch's full state, orbax), and at the end
backbone/ (the teacher's backbone: `train.run --init` and `vitjax.vit.load` take it), dino/ (student, teacher and
centre, vitjax/dino_model.py) and, where torch is installed, checkpoint.pth in DINO's own layout
(convert/flax_to_dino.py). Bad input (a missing or empty --frames, a foreign or busy --out, bad settings) is one
line on stderr and exit code 2; --out belongs to one process at a time (train/run_lock.py). --resume continues a
run as it was started: config.json keeps a second copy of the settings that shape the results ("started_with"), and
a setting edited since is refused naming the field (train/pretrain/config.py). What the video decoders print while
the frames are read (FFmpeg's "moov atom not found") is dropped when the frames are refused: the one line says it.
Several processes (TPU pod slice, GPU hosts): train/distributed.py's flags, as for train.run; every process reads the
frames and crops only its rows of each global batch, the weights equal one process's on as many devices, process 0
writes the outputs, and a dead process ends the others with one line, exit 3 (README "Pretraining on a TPU pod or
a GPU cluster").
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import cv2
import jax
import numpy as np
from tqdm import tqdm

from sim.client import SimError
from train import checkpoints, distributed, peer_watch, plots, run_lock
from train.pretrain import config as pretrain_config
from train.pretrain import dino_step, multicrop, patch_masks, sim_frames
from train.pretrain import frames as frame_source
from train.pretrain import schedules as dino_schedules
from train.datasets import loader as loader_lib
from train import run_metrics
from train.checkpoints import LatestCheckpoint
from train.steps import Placement
from vitjax import backbones, dino_head, dino_model, store, vit
from vitjax.atomic_dir import OutputRefused, check_output, write_whole
from cli.exit_codes import EXIT_REFUSED
from vitjax.execution import Execution

PHASE = "dino"  # metrics.jsonl's phase of every record
REFUSED = (pretrain_config.ConfigError, frame_source.FrameSourceError, store.CheckpointFormatError,
           run_metrics.MetricsError, run_lock.RunInUse, OutputRefused, SimError, distributed.DistributedError)
CURVES = ("loss", "teacher_temp", "momentum", "lr", "weight_decay")
PATCH_CURVES = ("cls_loss", "patch_loss")  # the two terms, with the patch loss


def multicrop_config(cfg) -> multicrop.MultiCropConfig:
    return multicrop.MultiCropConfig(global_size=cfg.global_size, local_size=cfg.local_size,
                                     local_crops_number=cfg.local_crops_number,
                                     global_crops_scale=tuple(cfg.global_crops_scale),
                                     local_crops_scale=tuple(cfg.local_crops_scale), p_jitter=cfg.p_jitter,
                                     jitter=(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue),
                                     p_grayscale=cfg.p_grayscale, p_solarize=cfg.p_solarize,
                                     blur=(cfg.p_blur_first, cfg.p_blur_second, cfg.p_blur_local))


def initial_backbone(cfg) -> tuple[dict | None, vit.ViTConfig, str]:
    """(params or None for a random init, config, a description of the source)."""
    if cfg.init == "random":
        return None, vit.ViTConfig(depth=cfg.blocks or 12), "random"
    path = Path(cfg.init)
    if not path.is_dir():
        raise pretrain_config.ConfigError(f"--init {path}: no such directory (a backbone directory, or random)")
    params, config = vit.load(path)
    entries, config = backbones.truncate({"backbone": params}, config, cfg.blocks, pretrain_config.ConfigError,
                                         f"the backbone {path}")
    return entries["backbone"], config, f"backbone {path}"


def model_of(cfg, vit_cfg: vit.ViTConfig) -> dino_step.DinoModel:
    head = dino_head.DINOHeadConfig(in_dim=vit_cfg.dim, out_dim=cfg.out_dim, hidden_dim=cfg.head_hidden,
                                    bottleneck_dim=cfg.bottleneck, norm_last_layer=cfg.norm_last_layer)
    return dino_step.DinoModel(vit_cfg, head, cfg.drop_path_rate, cfg.patch_loss_weight)


def mask_config(cfg) -> patch_masks.MaskConfig | None:
    """The global crops' masks, or None without the patch loss."""
    return patch_masks.MaskConfig(cfg.mask_prob, tuple(cfg.mask_ratio)) if cfg.patch_loss_weight else None


def sample(frame, rng, crops: multicrop.MultiCropConfig, masks: patch_masks.MaskConfig | None, patch: int):
    """One image's (global, local) crops and, with `masks`, its global crops' (2, gh, gw) masks drawn after them."""
    global_crops, local_crops = multicrop.multicrop(frame, rng, crops)
    if masks is None:
        return global_crops, local_crops
    grid = (crops.global_size // patch,) * 2
    return global_crops, local_crops, patch_masks.masks(rng, global_crops.shape[0], grid, masks)


def iterations_per_epoch(cfg, n_frames: int) -> int:
    size = cfg.epoch_size or n_frames
    if size > n_frames:
        raise pretrain_config.ConfigError(f"--epoch-size {size} is more than the {n_frames} frames of --frames")
    if size < cfg.batch_size:
        raise pretrain_config.ConfigError(f"an epoch of {size} frames is less than --batch-size {cfg.batch_size}")
    return size // cfg.batch_size


def epoch_batches(pool_loader, frames, cfg, epoch: int, niter: int, crops: multicrop.MultiCropConfig, patch: int,
                  rows: slice | None = None):
    """The epoch's batches (global (B, 2, G, G, 3), local (B, L, l, l, 3)[, masks (B, 2, G/8, G/8) with the patch
    loss]): frames in the order permutation(seed, epoch) (DINO's shuffled sampler, drop_last), crops and masks from
    sample_rng(seed, epoch, k). rows: only these rows of every batch (one process's share of a multi-process run:
    the same frames and crops as in the whole batch)."""
    order = np.random.default_rng([cfg.seed, epoch]).permutation(len(frames))[: niter * cfg.batch_size]
    masks = mask_config(cfg)
    keep = set(range(cfg.batch_size)[rows or slice(None)])
    jobs = [(lambda k=k, i=int(i): sample(frames[i], multicrop.sample_rng(cfg.seed, epoch, k), crops, masks, patch))
            for k, i in enumerate(order) if k % cfg.batch_size in keep]
    return loader_lib.batched(pool_loader.pool, jobs, len(keep), pool_loader.ahead)


def write_curves(out: Path, records: list[dict]) -> None:
    """curves.json ({name: per-epoch values}) and curves.png (loss, teacher temperature, teacher momentum)."""
    epochs = [r["epoch"] for r in records]
    names = CURVES + tuple(k for k in PATCH_CURVES if all(k in r for r in records))
    data = {"epoch": epochs} | {k: [r[k] for r in records] for k in names}
    write_whole(out / "curves.json", lambda p: p.write_text(json.dumps(data, indent=1) + "\n"))
    panels = [plots.panel({name: (epochs, data[key])}, title, []) for key, name, title in
              (("loss", "loss", "DINO loss per epoch"), ("teacher_temp", "teacher temp", "teacher temperature"),
               ("momentum", "momentum", "teacher EMA momentum"))]
    write_whole(out / "curves.png", lambda p: cv2.imwrite(str(p), np.concatenate(panels)[:, :, ::-1]))


def export(out: Path, state, model: dino_step.DinoModel, cfg, epochs: int, source: str) -> list[str]:
    """backbone/ (the teacher's), dino/ and, with torch, checkpoint.pth; returns what was written."""
    host = jax.device_get(state)
    host = host | {"student": dino_step.networks(host["student"])}  # DINO's layout: no iBOT masked_embed
    record = {"pretrain": str(out), "epochs": epochs, "init": source, "frames": cfg.frames}
    with checkpoints.orbax_quiet():
        vit.save(out / "backbone", host["teacher"]["backbone"], model.vit, record, overwrite=True)
        dino_model.save(out / "dino", host, model.vit, model.head, epochs, record, overwrite=True)
    written = ["backbone/", "dino/"]
    try:
        from convert import dino_export
        import torch  # noqa: F401
    except ImportError:
        print("train.pretrain: note: torch is not installed: no checkpoint.pth (python -m convert.flax_to_dino "
              f"--dino {out / 'dino'} --out FILE.pth writes it where torch is)", file=sys.stderr)
        return written
    dino_export.export(out / "dino", out / "checkpoint.pth", overwrite=True)
    return written + ["checkpoint.pth"]


def run(cfg, out: Path, frames: list, resumed: bool, kill_at=None) -> dict:
    crops = multicrop_config(cfg)
    backbone, vit_cfg, source = initial_backbone(cfg)
    problem = multicrop.check_sizes(crops, vit_cfg.patch_size)
    if problem:
        raise pretrain_config.ConfigError(problem)
    model = model_of(cfg, vit_cfg)
    niter = iterations_per_epoch(cfg, len(frames))
    sched = dino_schedules.schedules(cfg, niter, cfg.batch_size)
    key = jax.random.key(cfg.seed)
    params = dino_step.init_params(jax.random.fold_in(key, 0), model, backbone)
    abstract = checkpoints.abstract(jax.eval_shape(lambda p: dino_step.init_state(p, model), params))
    if not resumed and (out / "checkpoints").exists():
        raise pretrain_config.ConfigError(f"--out {out} holds checkpoints without a config.json; choose another --out")
    place = Placement.create(cfg.batch_size)
    if distributed.process_count() > 1 and place.mesh is None:
        raise pretrain_config.ConfigError(f"--batch-size {cfg.batch_size} is not a multiple of the "
                                          f"{jax.device_count()} devices of the run's processes")
    distributed.barrier("train.pretrain checked")  # every process has looked at --out: from here on it is written
    log = run_metrics.Metrics(out / "metrics.jsonl", write=distributed.is_main())
    ck = LatestCheckpoint(out / "checkpoints")
    try:
        start = ck.latest_epoch if resumed else 0
        if start > cfg.epochs:
            raise pretrain_config.ConfigError(f"{out / 'config.json'}: field 'epochs' is {cfg.epochs}, but the "
                                              f"checkpoints hold epoch {start} (edited?)")
        state = ck.load(start, abstract) if start else dino_step.init_state(params, model)
        if distributed.is_main():
            for warning in log.warnings:
                print(f"train.pretrain: warning: {warning}", file=sys.stderr)
            if not resumed:
                pretrain_config.write(cfg, out)
        log.keep_until({PHASE: start})
        state = place.state(state)
        step = dino_step.make_dino_step(model, clip_grad=cfg.clip_grad,
                                        execution=Execution(compute_dtype="bfloat16") if cfg.bf16 else None)
        drop_key = jax.random.fold_in(key, 1)
        pool = loader_lib.Loader(cfg.workers)
        try:
            for epoch in range(start, cfg.epochs):
                t0, losses = time.perf_counter(), []
                bar = tqdm(total=niter, desc=f"dino {epoch + 1}/{cfg.epochs}", unit="step", leave=False,
                           disable=not sys.stderr.isatty())
                batches = epoch_batches(pool, frames, cfg, epoch, niter, crops, vit_cfg.patch_size,
                                        place.rows(cfg.batch_size))
                for i, batch in enumerate(batches):
                    it = epoch * niter + i
                    if kill_at is not None and it == kill_at:
                        os.kill(os.getpid(), signal.SIGKILL)  # tests: die mid-epoch
                    hyper = dino_step.hyper_arrays(sched.at(it), jax.random.fold_in(drop_key, it))
                    global_crops, local_crops, *masks = place.local_batch(cfg.batch_size, *batch)
                    state, m = step(state, global_crops, local_crops, hyper, *masks)
                    losses.append(m)
                    bar.update(1)
                bar.close()
                host = jax.device_get(losses)  # [{"loss"[, "cls_loss", "patch_loss"]}] of every step
                means = {k: float(np.mean([x[k] for x in host])) for k in host[0]}
                loss = means["loss"]
                seconds = time.perf_counter() - t0
                last = sched.at(epoch * niter + niter - 1)
                record = {"phase": PHASE, "epoch": epoch + 1, "loss": loss, "lr": last["lr"],
                          "weight_decay": last["weight_decay"], "teacher_temp": last["teacher_temp"],
                          "momentum": last["momentum"], "step_s": seconds / niter,
                          "images_per_s": niter * cfg.batch_size / seconds,
                          **{k: v for k, v in means.items() if k != "loss"}}
                if not np.isfinite(loss):
                    raise pretrain_config.ConfigError(f"epoch {epoch + 1}: the loss is {loss}; stopping (DINO "
                                                      "stops too: try a lower --lr or --teacher-temp)")
                print(f"dino {epoch + 1}/{cfg.epochs}: loss {loss:.4f}, lr {last['lr']:.2e}, teacher temp "
                      f"{last['teacher_temp']:.4f}, momentum {last['momentum']:.5f}, {record['step_s'] * 1e3:.0f} "
                      f"ms/step, {record['images_per_s']:.1f} images/s"
                      + (f" (CLS {means['cls_loss']:.4f}, patch {means['patch_loss']:.4f})" if "patch_loss" in means
                         else ""), file=sys.stderr)
                log.append(record)
                ck.save(epoch + 1, state)  # every process: orbax coordinates them
                if distributed.is_main():
                    write_curves(out, log.records)
        finally:
            pool.close()
    finally:
        ck.close()
    written = export(out, state, model, cfg, cfg.epochs, source) if distributed.is_main() else []
    return {"epochs": cfg.epochs, "loss": log.records[-1]["loss"] if log.records else None, "written": written,
            "frames": len(frames), "steps": cfg.epochs * niter}


@contextlib.contextmanager
def decoders_quiet_on_refusal():
    """The process's stderr (fd 2) held aside while the frames are read: OpenCV's video backends print there from
    C (FFmpeg's "moov atom not found", the AVI reader's "Unexpected element"), beside the one line of a refusal.
    Dropped when the block raises (the refusal names the file), passed on when it succeeds (a warning about a
    partly damaged file stays visible)."""
    sys.stderr.flush()
    with tempfile.TemporaryFile() as held:
        saved = os.dup(2)
        os.dup2(held.fileno(), 2)
        ok = False
        try:
            yield
            ok = True
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            if ok:
                held.seek(0)
                said = held.read()
                if said:
                    os.write(2, said)


def _ours_or_empty(resume: bool):
    def owner(path: Path) -> str | None:
        if not path.is_dir():
            return "is a file, not a run directory"
        names = {p.name for p in path.iterdir()} - {run_lock.LOCK_NAME, sim_frames.FOLDER}  # frames: ours
        if not names:
            return None
        if (path / "config.json").is_file():
            return None if resume else "already holds a run; pass --resume to continue it or choose another --out"
        return "holds files that are not a train.pretrain run"

    return owner


def main(argv=None) -> int:
    parser = pretrain_config.parser(__doc__)
    distributed.add_flags(parser)
    args = parser.parse_args(argv)
    watched = peer_watch.supervise("train.pretrain", distributed.requested(args), argv)
    if watched is not None:
        return watched
    checkpoints.quiet_orbax_leftovers()
    out = Path(args.out)
    try:
        distributed.initialize(args)
        if args.resume and not (out / "config.json").is_file():
            raise pretrain_config.ConfigError(f"--resume: {out / 'config.json'} does not exist (nothing to resume)")
        inputs = [("--frames", args.frames)] if args.frames and sim_frames.frame_count(args.frames) is None else []
        check_output(out, overwrite=True, owner=_ours_or_empty(args.resume), inputs=inputs, flag="--out")
        with distributed.hold_run_lock(out, create=not args.resume, command="train.pretrain"):
            cfg = pretrain_config.resolve(args)
            source = cfg.frames
            if sim_frames.frame_count(source) is not None:  # --frames sim:N: rendered once into --out
                if distributed.is_main():  # rendered by process 0; the others find them after the barrier
                    sim_frames.ensure(source, out, cfg.seed)
                distributed.barrier("train.pretrain frames")
                source = sim_frames.ensure(source, out, cfg.seed)
            with decoders_quiet_on_refusal():
                frames = frame_source.read_frames(source, cfg.video_every)
            result = run(cfg, out, frames, args.resume, args.kill_at_step)
    except REFUSED as e:
        print(f"train.pretrain: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except jax.errors.JaxRuntimeError as e:
        if distributed.process_count() == 1:
            raise
        distributed.peer_lost("train.pretrain", e)  # a collective whose other end died
    except OSError as e:
        where = f"{e.filename}: " if e.filename else ""
        print(f"train.pretrain: error: {where}{e.strerror or e}", file=sys.stderr)
        return EXIT_REFUSED
    if not distributed.is_main():
        return 0
    print(f"pretrained {result['epochs']} epochs ({result['steps']} steps on {result['frames']} frames), final loss "
          f"{result['loss']:.4f}; wrote {', '.join(str(out / w) for w in result['written'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
