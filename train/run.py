"""Train the patch segmenter with the paper's recipe: head phase (frozen backbone), then full finetune.

    python -m train.run --data data/duckietown_sim --init runs/backbone --blocks 3 --out runs/train
    python -m train.run --data data/duckietown_sim --init random --preset cpu --out runs/cpu
    python -m train.run --out runs/train --resume

--init: a backbone directory (python -m convert.dino_to_flax), `random`, or a run directory (its exported model:
backbone and head). --phase both (default) trains the head, then finetunes everything starting from the best
head checkpoint; --phase head / finetune run one. Every epoch is validated (mAcc / mIoU / F1 over pooled patches);
orbax keeps the latest and the best checkpoint per phase. --resume continues a killed run exactly: an epoch's
data and augmentations depend only on (seed, phase, epoch), so a resumed run ends with the same metrics as an
uninterrupted one. Outputs in --out: config.json, metrics.jsonl, curves.png, checkpoints/, model/ (best model of
the last phase, for `vitjax.load`), test_metrics.json, predictions.png. Bad input: one line on stderr, exit 2.
"""

from __future__ import annotations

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

from train import checkpoints, evaluate, plots, run_config, steps, voc_dataset
from train import loader as loader_lib
from vitjax import heads, segmenter, store, vit
from vitjax.cli_exit import EXIT_REFUSED


def _truncate(params, config: vit.ViTConfig, blocks):
    if blocks is None or blocks == config.depth:
        return params, config
    if blocks > config.depth:
        raise run_config.ConfigError(f"--blocks {blocks}: the backbone has only {config.depth} blocks")
    params = dict(params, blocks={str(i): params["blocks"][str(i)] for i in range(blocks)})
    return params, dataclasses.replace(config, depth=blocks)


def initial_params(cfg: run_config.RunConfig, num_classes: int):
    """(params {"backbone", "head"}, SegmenterConfig, source description)."""
    key = jax.random.key(cfg.seed)
    head_cfg = heads.HeadConfig(cfg.head, num_classes)
    head = heads.init(jax.random.fold_in(key, 1), head_cfg)
    if cfg.init == "random":
        print("train.run: warning: --init random trains from an untrained backbone; the paper's results need "
              "the DINO weights (python -m convert.dino_to_flax)", file=sys.stderr)
        vit_cfg = vit.ViTConfig(depth=cfg.blocks or 12)
        return {"backbone": vit.init(jax.random.fold_in(key, 0), vit_cfg), "head": head}, \
            segmenter.SegmenterConfig(vit_cfg, head_cfg), "random"
    path = Path(cfg.init)
    if (path / "model" / "model.json").is_file() or (path / "model.json").is_file():
        model = segmenter.load(path)
        if model.config.head != head_cfg:
            raise run_config.ConfigError(f"--init {path}: its head {model.config.head} differs from {head_cfg}")
        backbone, vit_cfg = _truncate(model.params["backbone"], model.config.vit, cfg.blocks)
        return {"backbone": backbone, "head": model.params["head"]}, segmenter.SegmenterConfig(vit_cfg, head_cfg), \
            f"run {path}"
    if not path.is_dir():
        raise run_config.ConfigError(f"--init {path}: no such directory (a backbone dir, a run dir, or random)")
    backbone, vit_cfg = _truncate(*vit.load(path), cfg.blocks)
    if cfg.phase == "finetune":
        print("train.run: warning: --phase finetune from a backbone starts with an untrained head; the paper "
              "finetunes from the best head checkpoint (--init RUN_DIR of a head run)", file=sys.stderr)
    return {"backbone": backbone, "head": head}, segmenter.SegmenterConfig(vit_cfg, head_cfg), f"backbone {path}"


class Metrics:
    """RUN/metrics.jsonl: one record per finished epoch, written before that epoch's checkpoint."""

    def __init__(self, path: Path):
        self.path = path
        self.records = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []

    def keep_until(self, done: dict) -> None:
        """On resume: drop records of epochs whose checkpoint was never written (killed between the two)."""
        self.records = [r for r in self.records if r["epoch"] <= done.get(r["phase"], 0)]
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in self.records))
        os.replace(tmp, self.path)

    def append(self, record: dict) -> None:
        self.records.append(record)
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())


def train_phase(phase, phase_index, cfg, model_cfg, params, data, loader, place, log: Metrics, kill_at):
    """Run (or resume) one phase; returns the best state's params (host arrays) and its validation metrics.

    kill_at (tests only): SIGKILL this process before global step `kill_at` (counted over all phases).
    """
    out = Path(cfg.out)
    ck = checkpoints.PhaseCheckpoints(out / "checkpoints" / phase)
    tx = steps.optimizer(phase, params, cfg.lr_head if phase == "head" else cfg.lr_finetune)
    abstract = checkpoints.abstract(jax.eval_shape(lambda p: steps.init_state(p, tx), params))
    start = ck.latest_epoch
    state = ck.load(start, abstract) if start else steps.init_state(params, tx)
    state = place.state(state)
    step = steps.make_train_step(model_cfg, tx, phase)
    eval_step = steps.make_eval_step(model_cfg)
    patches = cfg.batch_size * (cfg.resolution // 8) ** 2
    n_steps = cfg.epoch_size // cfg.batch_size
    epochs = cfg.epochs(phase)
    offset = sum(cfg.epochs(p) for p in cfg.phases[:phase_index]) * n_steps
    for epoch in range(start + 1, epochs + 1):
        bar = tqdm(total=n_steps, desc=f"{phase} {epoch}/{epochs}", unit="step", leave=False,
                   disable=not sys.stderr.isatty())  # logs get the per-epoch line below
        t0, losses = time.perf_counter(), []
        batches = loader.train_epoch(data["train"], cfg.resolution, cfg.batch_size, (cfg.seed, phase_index), epoch,
                                     cfg.epoch_size)
        for i, (images, labels) in enumerate(batches):
            if kill_at is not None and offset + (epoch - 1) * n_steps + i == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)  # tests: die mid-epoch, mid-phase
            state, m = step(state, *place.batch(images, labels))
            losses.append(m["loss"])
            bar.update(1)
            if i % 10 == 0:  # reading the loss syncs with the device: not every step
                bar.set_postfix(loss=f"{float(m['loss']):.4f}", patches_s=f"{bar.n * patches / max(bar.format_dict['elapsed'], 1e-9):,.0f}")
        train_loss = float(np.mean(jax.device_get(losses)))
        train_s = time.perf_counter() - t0
        bar.close()
        val = evaluate.evaluate(state["params"], model_cfg, data["val"], cfg.resolution, loader, place,
                                cfg.batch_size, eval_step)
        record = {"phase": phase, "epoch": epoch, "train_loss": train_loss, "val_loss": val["loss"],
                  "val_macc": val["macc"], "val_miou": val["miou"], "val_f1": val["f1"], "val_acc": val["acc"],
                  "step_s": train_s / n_steps, "patches_per_s": n_steps * patches / train_s,
                  "epoch_s": time.perf_counter() - t0}
        print(f"{phase} {epoch}/{epochs}: train loss {train_loss:.4f}, val loss {val['loss']:.4f}, "
              f"mAcc {val['macc']:.4f}, mIoU {val['miou']:.4f}, F1 {val['f1']:.4f}, "
              f"{record['step_s'] * 1e3:.0f} ms/step", file=sys.stderr)
        log.append(record)
        ck.save(epoch, state, val["macc"])
        plots.curves(log.records, out / "curves.png")
    best = ck.best_epoch
    best_state = ck.load(best, abstract)
    best_metrics = next((r for r in log.records if r["phase"] == phase and r["epoch"] == best),
                        {"phase": phase, **ck.best_metrics()})  # metrics.jsonl lost: orbax's copy
    ck.close()
    return jax.device_get(best_state["params"]), best_metrics


def run(cfg: run_config.RunConfig, kill_at=None) -> dict:
    out = Path(cfg.out)
    voc_dataset.check_resolution(cfg.resolution)
    class_names = voc_dataset.read_class_names(cfg.data)
    data = {s: voc_dataset.load_split(cfg.data, s, len(class_names)) for s in ("train", "val", "test")}
    params, model_cfg, source = initial_params(cfg, len(class_names))
    info = {"model": {"vit": dataclasses.asdict(model_cfg.vit), "head": dataclasses.asdict(model_cfg.head),
                      "class_names": class_names, "init": source},
            "versions": {"jax": jax.__version__, "devices": [str(d) for d in jax.devices()]}}
    if not (out / "config.json").exists():
        run_config.write(cfg, info)
    log = Metrics(out / "metrics.jsonl")
    done = {}
    for p in cfg.phases:
        ck = checkpoints.PhaseCheckpoints(out / "checkpoints" / p)
        done[p] = ck.latest_epoch
        ck.close()
    log.keep_until(done)
    place = steps.Placement.create(cfg.batch_size)
    if jax.device_count() > 1 and place.mesh is None:
        print(f"train.run: warning: {jax.device_count()} devices but --batch-size {cfg.batch_size} is not a "
              "multiple of their count: training on one device", file=sys.stderr)
    loader = loader_lib.Loader(cfg.workers)
    try:
        for index, phase in enumerate(cfg.phases):
            params, best = train_phase(phase, index, cfg, model_cfg, params, data, loader, place, log, kill_at)
            segmenter.save(out / "model", params, model_cfg, class_names, cfg.resolution,
                           {"run": str(out), "phase": phase, "epoch": best["epoch"], "val_macc": best["val_macc"],
                            "init": source})
        test, shown = evaluate.evaluate(jax.device_put(params), model_cfg, data["test"], cfg.resolution, loader,
                                        place, cfg.batch_size, keep=6)
    finally:
        loader.close()
    test |= {"split": "test", "resolution": cfg.resolution, "phase": best["phase"], "epoch": best["epoch"]}
    (out / "test_metrics.json").write_text(json.dumps(test, indent=2) + "\n")
    plots.predictions(shown, out / "predictions.png")
    plots.curves(log.records, out / "curves.png")
    return test


def main(argv=None) -> int:
    args = run_config.parser(__doc__).parse_args(argv)
    try:
        cfg = run_config.resolve(args)
        test = run(cfg, args.kill_at_step)
    except (run_config.ConfigError, voc_dataset.DatasetError, store.CheckpointFormatError) as e:
        print(f"train.run: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"test ({test['patches']} patches at {test['resolution']}, best {test['phase']} epoch {test['epoch']}): "
          f"mIoU {test['miou']:.4f} mAcc {test['macc']:.4f} F1 {test['f1']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
