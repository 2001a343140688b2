"""Train the patch segmenter with the paper's recipe: head phase (frozen backbone), then full finetune.

    python -m train.run --data data/duckietown_sim --init runs/backbone --blocks 3 --out runs/train
    python -m train.run --data data/duckietown_sim --init random --preset cpu --out runs/cpu
    python -m train.run --data data/duckietown_sim --init random --arch cnn24 --preset cpu --out runs/cpu_cnn24
    python -m train.run --out runs/train --resume
    python -m train.run --data data/duckietown_sim --init random --preset cpu --batch-size 4 --out runs/mp \
        --coordinator 127.0.0.1:29500 --num-processes 2 --process-id 0     # and --process-id 1 beside it

--init: a backbone directory (python -m convert.dino_to_flax: a ViT or a ResNet-50 cut), `random` (--arch vit,
cnn24 or cnn32; default vit), or a run directory (its exported model: backbone and head). A CNN backbone's
BatchNorm keeps its running statistics in both phases (train/steps.py says why); a random CNN's are first
measured on the first training frames (calibrate_statistics). --phase both (default) trains the head, then
finetunes everything starting from the best head checkpoint; --phase head / finetune run one. Every epoch is
validated (mAcc / mIoU / F1 over pooled patches); orbax keeps the latest and the best checkpoint per phase. --resume continues a killed run exactly: an epoch's
data and augmentations depend only on (seed, phase, epoch), so a resumed run ends with the same metrics as an
uninterrupted one. Outputs in --out: config.json, metrics.jsonl, curves.png, checkpoints/, model/ (best model of
the last phase, for `vitjax.load`), test_metrics.json, predictions.png. Bad input: one line on stderr, exit 2.

A run directory belongs to one process (train/run_lock.py): a second train.run on it, new or --resume, is
refused while the first lives; the lock goes with its holder, SIGKILL included. --resume continues the directory
--out names, wherever it was created (config.json's "out" is only a record): after `mv A B`, `--out B --resume`
continues B; a copy never writes into its original. Everything --resume reads is checked before anything is
written: config.json strictly (train/run_config.py), the dataset's classes against the run's, metrics.jsonl (a
torn last line is dropped with a warning), and every checkpoint orbax holds: a damaged one is set aside to
checkpoints/damaged/ and the run continues from the newest intact one (the best of the phase, or the previous
phase's best, restarting the phase), saying which; none intact is refused. Storage errors during the run (a full
disk, orbax or OS errors) are one line, exit 2, and keep the checkpoints written before.

Several processes (one per host, or per GPU): --coordinator HOST:PORT --num-processes N --process-id I in each, or
--distributed on a TPU VM slice, or nothing under SLURM's srun (train/distributed.py). Each process prepares its
rows of every global batch, the results equal one process's on as many devices, process 0 writes the run's files,
orbax checkpoints are written by all, and a dead process ends the others with one line, exit 3
(train/peer_watch.py), within --coordinator-timeout seconds.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import sys
import time
from pathlib import Path

import jax
import numpy as np

from tqdm import tqdm

from train import checkpoints, distributed, peer_watch, plots, run_config, run_lock, run_metrics, steps
from train.scoring import evaluate
from train.datasets import augment
from train.datasets import voc as voc_dataset
from train.datasets import loader as loader_lib
from vitjax import backbones, heads, preprocess, resnet, segmenter, store
from cli.exit_codes import EXIT_REFUSED
from vitjax.atomic_dir import write_whole
from vitjax.execution import Execution
from vitjax.resolution import check_resolution

REFUSED = (run_config.ConfigError, voc_dataset.DatasetError, store.CheckpointFormatError, run_metrics.MetricsError,
           run_lock.RunInUse, distributed.DistributedError)


def _check_arch(cfg: run_config.RunConfig, config, where) -> None:
    if cfg.arch is not None and cfg.arch != backbones.arch(config):
        raise run_config.ConfigError(f"--arch {cfg.arch}: {where} holds a {backbones.name(config)} backbone")


def initial_params(cfg: run_config.RunConfig, num_classes: int, warn: bool = True):
    """(params {"backbone", "head"} (+ "batch_stats" for a CNN), SegmenterConfig, source description). warn:
    about the recipe (a resumed run said it when it started)."""
    key = jax.random.key(cfg.seed)
    if cfg.init == "random":
        if warn:
            print("train.run: warning: --init random trains from an untrained backbone; the paper's results need "
                  "the DINO weights (python -m convert.dino_to_flax)", file=sys.stderr)
        config = run_config.random_backbone(cfg)
        model_cfg = segmenter.SegmenterConfig(config, _head_config(cfg, config, num_classes))
        return segmenter.init(key, model_cfg), model_cfg, "random"
    path = Path(cfg.init)
    if (path / "model" / "model.json").is_file() or (path / "model.json").is_file():
        model = segmenter.load(path)
        _check_arch(cfg, model.config.backbone, f"--init {path}")
        head_cfg = _head_config(cfg, model.config.backbone, num_classes)
        if model.config.head != head_cfg:
            raise run_config.ConfigError(f"--init {path}: its head {model.config.head} differs from {head_cfg}")
        entries = {k: v for k, v in model.params.items() if k != "head"}
        entries, config = backbones.truncate(entries, model.config.backbone, cfg.blocks, run_config.ConfigError)
        return {**entries, "head": model.params["head"]}, segmenter.SegmenterConfig(config, head_cfg), \
            f"run {path}"
    if not path.is_dir():
        raise run_config.ConfigError(f"--init {path}: no such directory (a backbone dir, a run dir, or random)")
    entries, config = backbones.load(path)
    _check_arch(cfg, config, f"--init {path}")
    entries, config = backbones.truncate(entries, config, cfg.blocks, run_config.ConfigError)
    if cfg.phase == "finetune" and warn:
        print("train.run: warning: --phase finetune from a backbone starts with an untrained head; the paper "
              "finetunes from the best head checkpoint (--init RUN_DIR of a head run)", file=sys.stderr)
    head_cfg = _head_config(cfg, config, num_classes)
    head = heads.init(jax.random.fold_in(key, 1), head_cfg)  # segmenter.init's head key
    return {**entries, "head": head}, segmenter.SegmenterConfig(config, head_cfg), f"backbone {path}"


CALIBRATION_FRAMES = 16  # the training frames a random CNN backbone's BatchNorm statistics are measured on


def calibrate_statistics(params: dict, model_cfg, split, resolution: int) -> dict:
    """A random ResNet cut's BatchNorm running statistics measured on the first CALIBRATION_FRAMES training
    frames (resized as for evaluation, no augmentation; vitjax.resnet.calibrated_statistics). A random backbone's
    (0, 1) statistics match none of its activations, and the statistics stay frozen while training."""
    n = min(len(split), CALIBRATION_FRAMES)
    images = np.stack([augment.resize(split.images[i], split.labels[i], resolution)[0] for i in range(n)])
    variables = {"params": params["backbone"], "batch_stats": params[backbones.STATS]}
    variables = resnet.calibrated_statistics(variables, model_cfg.backbone, preprocess.normalize_uint8(images))
    return {**params, backbones.STATS: variables["batch_stats"]}


def _head_config(cfg: run_config.RunConfig, backbone, num_classes: int) -> heads.HeadConfig:
    return heads.HeadConfig(cfg.head, num_classes, dim=backbones.feature_dim(backbone))


def check_labelled(data: dict, resolution: int, where) -> None:
    """Refuse data with nothing to learn from or score, before the first epoch rather than after it: a training
    split whose every pixel is -1 (ignore), or a val/test split with no labelled patch at `resolution`."""
    if not any((label >= 0).any() for label in data["train"].labels):
        raise voc_dataset.DatasetError(f"{where}: every label of split 'train' is -1 (ignore): no labelled pixel, "
                                       "nothing to learn from")
    for name in ("val", "test"):
        if not any((augment.targets(label, resolution) >= 0).any() for label in data[name].labels):
            raise voc_dataset.DatasetError(f"{where}: split {name!r} has no labelled patch at resolution "
                                           f"{resolution} (every label is -1 there): nothing to score")


def check_same_run(path, saved: dict, model: dict) -> None:
    """--resume: the model the settings give must be the one config.json recorded (and the checkpoints hold);
    names the setting that differs (an edited config.json), instead of orbax failing on shapes later."""
    now = json.loads(json.dumps(model))  # as config.json holds it (tuples as lists)
    named = {"vit.depth": "blocks", "resnet.arch": "arch", "head.kind": "head"}  # the rest comes from --init
    for part in (*backbones.RECORD_KEYS.values(), "head"):
        if part not in now and part not in saved:
            continue
        given, made = now.get(part) or {}, saved.get(part) or {}
        for key in sorted(set(given) | set(made)):
            if given.get(key) != made.get(key):
                raise run_config.ConfigError(
                    f"{path}: the settings give model.{part}.{key} = {given.get(key)!r}, but the run was made "
                    f"with {made.get(key)!r} (field {named.get(f'{part}.{key}', 'init')!r} edited?)")
    if now["init"] != saved["init"]:
        raise run_config.ConfigError(f"{path}: the settings give model.init = {now['init']!r}, but the run was "
                                     f"made with {saved['init']!r} (field 'init' edited?)")


def _abstract_state(phase: str, cfg, params):
    tx = steps.optimizer(phase, params, cfg.lr_head if phase == "head" else cfg.lr_finetune)
    return tx, checkpoints.abstract(jax.eval_shape(lambda p: steps.init_state(p, tx), params))


def resume_points(cfg, params) -> tuple[dict, list, list]:
    """--resume: check every checkpoint orbax holds (nothing is written yet).

    Returns ({phase: epoch to continue from}, [(phase, epoch) to set aside], [warnings]). A damaged checkpoint is
    set aside and the phase continues from its newest intact one; a phase with none intact starts again from the
    previous phase's best; the first phase with none intact is refused (CheckpointError)."""
    out = Path(cfg.out)
    # what config.json's settings must agree with even for a run without the "settings" record (run_config)
    for phase in steps.PHASES:
        held = out / "checkpoints" / phase
        if phase not in cfg.phases and held.is_dir() and any(p.name.isdigit() for p in held.iterdir()):
            raise run_config.ConfigError(f"{out / 'config.json'}: field 'phase' is {cfg.phase!r}, but {held} holds "
                                         f"checkpoints of phase {phase} (edited?)")
    start, aside, warnings, best = {}, [], [], {}
    for index, phase in enumerate(cfg.phases):
        directory = out / "checkpoints" / phase
        if not directory.is_dir():  # never started (and nothing created while checking)
            start[phase] = 0
            continue
        survey = checkpoints.survey(directory, _abstract_state(phase, cfg, params)[1])
        beyond = max({**survey.intact, **survey.damaged}, default=0)
        if beyond > cfg.epochs(phase):
            raise run_config.ConfigError(f"{out / 'config.json'}: field 'epochs_{phase}' is {cfg.epochs(phase)}, "
                                         f"but {directory} holds epoch {beyond} (edited?)")
        best[phase] = survey.best
        start[phase] = max(survey.intact, default=0)
        if not survey.damaged:
            continue
        which = "; ".join(f"{directory / str(e)} ({why})" for e, why in sorted(survey.damaged.items()))
        previous = cfg.phases[index - 1] if index else None
        if survey.intact:
            then = f"resuming from {phase} epoch {start[phase]}, the newest intact checkpoint of the phase"
        elif previous is not None and best.get(previous) is not None:
            then = (f"resuming from {previous} epoch {best[previous]}, the best of phase {previous}: {phase} starts "
                    "again at epoch 1")
        else:
            raise checkpoints.CheckpointError(f"no intact checkpoint to resume from in {directory}: damaged {which}")
        aside += [(phase, e) for e in sorted(survey.damaged)]
        warnings.append(f"damaged checkpoint {which}: set aside in {out / 'checkpoints' / 'damaged'}; {then}")
    # a phase with progress in a later one is finished, even if its latest checkpoint was set aside: not re-run
    for index, phase in enumerate(cfg.phases):
        if any(start[later] for later in cfg.phases[index + 1:]):
            start[phase] = cfg.epochs(phase)
    return start, aside, warnings


def _export(out: Path, params, model_cfg, class_names, cfg, source: dict) -> None:
    """RUN/model for vitjax.load; replaced whole or kept (the store writes a temporary sibling first)."""
    try:
        with checkpoints.orbax_quiet():
            segmenter.save(out / "model", params, model_cfg, class_names, cfg.resolution, source)
    except store.CheckpointFormatError:
        raise
    except Exception as e:  # orbax/tensorstore raise ValueError and others for a failed write (a full disk)
        raise checkpoints.CheckpointError(f"cannot write {out / 'model'}: {checkpoints.reason(e)}; the previous "
                                          "model is kept") from None


def train_phase(phase, phase_index, cfg, model_cfg, params, data, loader, place, log, kill_at, start: int):
    """Run (or resume after epoch `start`) one phase; returns the best state's params (host arrays) and its
    validation metrics.

    kill_at (tests only): SIGKILL this process before global step `kill_at` (counted over all phases).
    """
    ck = checkpoints.PhaseCheckpoints(Path(cfg.out) / "checkpoints" / phase)
    try:
        result = _train_phase(ck, phase, phase_index, cfg, model_cfg, params, data, loader, place, log, kill_at, start)
    except BaseException:
        with contextlib.suppress(checkpoints.CheckpointError):
            ck.close()  # after a failed save orbax raises it again here: the first report is the one
        raise
    ck.close()
    return result


def _train_phase(ck, phase, phase_index, cfg, model_cfg, params, data, loader, place, log, kill_at, start):
    out = Path(cfg.out)
    tx, abstract = _abstract_state(phase, cfg, params)
    epochs = cfg.epochs(phase)
    if start < epochs:
        state = place.state(ck.load(start, abstract) if start else steps.init_state(params, tx))
    step = steps.make_train_step(model_cfg, tx, phase, Execution(compute_dtype=cfg.compute_dtype))
    eval_step = steps.make_eval_step(model_cfg)
    patches = cfg.batch_size * (cfg.resolution // 8) ** 2
    n_steps = cfg.epoch_size // cfg.batch_size
    offset = sum(cfg.epochs(p) for p in cfg.phases[:phase_index]) * n_steps
    for epoch in range(start + 1, epochs + 1):
        bar = tqdm(total=n_steps, desc=f"{phase} {epoch}/{epochs}", unit="step", leave=False,
                   disable=not sys.stderr.isatty())  # logs get the per-epoch line below
        t0, losses = time.perf_counter(), []
        batches = loader.train_epoch(data["train"], cfg.resolution, cfg.batch_size, (cfg.seed, phase_index), epoch,
                                     cfg.epoch_size, rows=place.rows(cfg.batch_size))
        for i, (images, labels) in enumerate(batches):
            if kill_at is not None and offset + (epoch - 1) * n_steps + i == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)  # tests: die mid-epoch, mid-phase
            state, m = step(state, *place.local_batch(cfg.batch_size, images, labels))
            losses.append(m["loss"])
            bar.update(1)
            if i % 10 == 0:  # reading the loss syncs with the device: not every step
                bar.set_postfix(loss=f"{float(m['loss']):.4f}", patches_s=f"{bar.n * patches / max(bar.format_dict['elapsed'], 1e-9):,.0f}")
        train_loss = float(np.mean(jax.device_get(losses)))
        train_s = time.perf_counter() - t0
        bar.close()
        val = evaluate(state["params"], model_cfg, data["val"], cfg.resolution, loader, place, cfg.batch_size,
                       eval_step)
        record = {"phase": phase, "epoch": epoch, "train_loss": train_loss, "val_loss": val["loss"],
                  "val_macc": val["macc"], "val_miou": val["miou"], "val_f1": val["f1"], "val_acc": val["acc"],
                  "step_s": train_s / n_steps, "patches_per_s": n_steps * patches / train_s,
                  "epoch_s": time.perf_counter() - t0}
        print(f"{phase} {epoch}/{epochs}: train loss {train_loss:.4f}, val loss {val['loss']:.4f}, "
              f"mAcc {val['macc']:.4f}, mIoU {val['miou']:.4f}, F1 {val['f1']:.4f}, "
              f"{record['step_s'] * 1e3:.0f} ms/step", file=sys.stderr)
        log.append(record)
        ck.save(epoch, state, val["macc"])  # every process: orbax coordinates them
        if distributed.is_main():
            write_whole(out / "curves.png", lambda path: plots.curves(log.records, path))
    best = ck.best_epoch
    if best is None:
        raise checkpoints.CheckpointError(f"{ck.directory} holds no checkpoint with its validation score")
    best_state = ck.load(best, abstract)
    best_metrics = next((r for r in log.records if r["phase"] == phase and r["epoch"] == best),
                        {"phase": phase, **ck.best_metrics()})  # metrics.jsonl lost: orbax's copy
    return jax.device_get(best_state["params"]), best_metrics


def write_start(cfg, info, log, aside, start, warnings, resumed: bool) -> None:
    """What a run writes once every check passed (process 0): the warnings, config.json, damaged checkpoints set
    aside, metrics.jsonl cut back to the checkpoints kept."""
    out = Path(cfg.out)
    for warning in log.warnings + warnings:
        print(f"train.run: warning: {warning}", file=sys.stderr)
    if not resumed:
        run_config.write(cfg, info)
    for phase, epoch in aside:
        checkpoints.set_aside(out / "checkpoints" / phase, epoch, out)
    log.keep_until(start)


def run(cfg: run_config.RunConfig, kill_at=None, resumed: bool = False) -> dict:
    """Train, validate, export and test the run in cfg.out (which the caller has locked). With `resumed`, the
    run directory's state is checked whole before the first write (see the module docstring)."""
    out = Path(cfg.out)
    voc_dataset.check_resolution(cfg.resolution)
    class_names = voc_dataset.read_class_names(cfg.data)
    if resumed:
        path = out / "config.json"
        saved = run_config.read(path)[1].get("model")
        run_config.check_model_record(path, saved)
        run_config.check_unchanged(path, cfg, saved)
        if list(class_names) != list(saved["class_names"]):
            raise run_config.ConfigError(f"--data {cfg.data} has the classes {list(class_names)}, but the run in "
                                         f"{out} was trained on {list(saved['class_names'])}")
    data = {s: voc_dataset.load_split(cfg.data, s, len(class_names)) for s in ("train", "val", "test")}
    check_labelled(data, cfg.resolution, f"--data {cfg.data}")
    params, model_cfg, source = initial_params(cfg, len(class_names), warn=not resumed)
    check_resolution(cfg.resolution, "--resolution", backbones.granularity(model_cfg.backbone), run_config.ConfigError)
    if cfg.init == "random" and backbones.STATS in params:  # deterministic: a resumed run computes the same
        params = calibrate_statistics(params, model_cfg, data["train"], cfg.resolution)
    info = {"model": {**backbones.to_record(model_cfg.backbone), "head": dataclasses.asdict(model_cfg.head),
                      "class_names": class_names, "init": source, "settings": run_config.trained_with(cfg)},
            "versions": {"jax": jax.__version__, "devices": [str(d) for d in jax.devices()]}}
    if not resumed and ((out / "checkpoints").exists() or (out / "metrics.jsonl").exists()):
        raise run_config.ConfigError(f"--out {out} holds the checkpoints or metrics of a run without its config.json; "
                                     "choose another --out")
    log = run_metrics.Metrics(out / "metrics.jsonl", write=distributed.is_main())
    start, aside, warnings = {p: 0 for p in cfg.phases}, [], []
    if resumed:
        check_same_run(out / "config.json", saved, info["model"])
        start, aside, warnings = resume_points(cfg, params)
    place = steps.Placement.create(cfg.batch_size)
    if distributed.process_count() > 1 and place.mesh is None:
        raise run_config.ConfigError(f"--batch-size {cfg.batch_size} is not a multiple of the {jax.device_count()} "
                                     f"devices of the run's {distributed.process_count()} processes")
    # every check passed (in every process): from here on process 0 writes the run's files
    distributed.barrier("train.run checked")
    if distributed.is_main():
        write_start(cfg, info, log, aside, start, warnings, resumed)
    else:
        log.keep_until(start)  # in memory only
    distributed.barrier("train.run started")
    if jax.device_count() > 1 and place.mesh is None:
        print(f"train.run: warning: {jax.device_count()} devices but --batch-size {cfg.batch_size} is not a "
              "multiple of their count: training on one device", file=sys.stderr)
    loader = loader_lib.Loader(cfg.workers)
    try:
        for index, phase in enumerate(cfg.phases):
            params, best = train_phase(phase, index, cfg, model_cfg, params, data, loader, place, log, kill_at,
                                       start[phase])
            record = {"run": str(out), "phase": phase, "epoch": best["epoch"], "val_macc": best["val_macc"],
                      "init": source}
            if distributed.process_count() == 1:
                _export(out, params, model_cfg, class_names, cfg, record)
        if distributed.process_count() > 1 and distributed.is_main():
            # once, after the last phase: a write by process 0 alone advances its orbax operation counter only,
            # and the processes' counters must agree while checkpoints are still being written together
            _export(out, params, model_cfg, class_names, cfg, record)
        test, shown = evaluate(place.state(params), model_cfg, data["test"], cfg.resolution, loader, place,
                               cfg.batch_size, keep=6)
    finally:
        loader.close()
    test |= {"split": "test", "resolution": cfg.resolution, "phase": best["phase"], "epoch": best["epoch"]}
    if not distributed.is_main():
        return test
    write_whole(out / "test_metrics.json", lambda path: path.write_text(json.dumps(test, indent=2) + "\n"))
    write_whole(out / "predictions.png", lambda path: plots.predictions(shown, path))
    write_whole(out / "curves.png", lambda path: plots.curves(log.records, path))
    return test


def _storage_message(e: OSError) -> str:
    if e.filename and e.strerror:
        return f"cannot write {e.filename}: {e.strerror}"
    return str(e) or type(e).__name__


def main(argv=None) -> int:
    parser = run_config.parser(__doc__)
    distributed.add_flags(parser)
    args = parser.parse_args(argv)
    watched = peer_watch.supervise("train.run", distributed.requested(args), argv)
    if watched is not None:
        return watched
    checkpoints.quiet_orbax_leftovers()
    try:
        distributed.initialize(args)
        if args.resume and not Path(args.out).is_dir():
            raise run_config.ConfigError(f"--resume: {Path(args.out) / 'config.json'} does not exist "
                                         "(nothing to resume)")
        # the lock comes first: the "already holds a run" check and everything after it see one process only
        with distributed.hold_run_lock(args.out, create=not args.resume, command="train.run"):
            cfg = run_config.resolve(args)
            test = run(cfg, args.kill_at_step, resumed=args.resume)
    except REFUSED as e:
        print(f"train.run: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except jax.errors.JaxRuntimeError as e:
        if distributed.process_count() == 1:
            raise
        distributed.peer_lost("train.run", e)  # a collective whose other end died
    except OSError as e:  # storage: a full disk, a read-only or vanished directory
        print(f"train.run: error: {_storage_message(e)}", file=sys.stderr)
        return EXIT_REFUSED
    if not distributed.is_main():
        return 0
    print(f"test ({test['patches']} patches at {test['resolution']}, best {test['phase']} epoch {test['epoch']}): "
          f"mIoU {test['miou']:.4f} mAcc {test['macc']:.4f} F1 {test['f1']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
