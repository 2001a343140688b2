"""DINO's per-iteration schedules as numpy arrays (main_dino.py / utils.cosine_scheduler), computed on the host.

    lr            linear warm-up from 0 over `warmup_epochs`, then cosine from lr * batch / 256 to `min_lr`
    weight decay  cosine from 0.04 to 0.4 (applied to the decayed group only)
    momentum      the teacher's EMA momentum, cosine from 0.996 to 1
    teacher temp  per EPOCH in DINO (DINOLoss.teacher_temp_schedule): linear from `warmup_teacher_temp` to
                  `teacher_temp` over `warmup_teacher_temp_epochs` epochs, then constant; spread over the
                  iterations of each epoch here so that every schedule is indexed by the global iteration
    freeze last   True while epoch < `freeze_last_layer` (utils.cancel_gradients_last_layer)

`cosine_scheduler(base, final, epochs, niter)[it] = final + (base - final) / 2 * (1 + cos(pi * i / n))` with
i the iteration after the warm-up and n the number of iterations after it (so the last value is not quite
`final`, as in DINO).
"""

from __future__ import annotations

import dataclasses

import numpy as np

LR_REFERENCE_BATCH = 256  # DINO's linear scaling rule: --lr is for a total batch of 256


def cosine_scheduler(base_value: float, final_value: float, epochs: int, niter_per_ep: int, warmup_epochs: int = 0,
                     start_warmup_value: float = 0.0) -> np.ndarray:
    """(epochs * niter_per_ep,) float64 values: DINO's utils.cosine_scheduler."""
    warmup_iters = warmup_epochs * niter_per_ep
    warmup = np.linspace(start_warmup_value, base_value, warmup_iters) if warmup_epochs > 0 else np.array([])
    iters = np.arange(epochs * niter_per_ep - warmup_iters)
    schedule = final_value + 0.5 * (base_value - final_value) * (1 + np.cos(np.pi * iters / len(iters)))
    schedule = np.concatenate((warmup, schedule))
    if len(schedule) != epochs * niter_per_ep:  # warm-up longer than the run
        raise ValueError(f"warm-up of {warmup_epochs} epochs does not fit in {epochs} epochs")
    return schedule


def teacher_temp_per_epoch(warmup_teacher_temp: float, teacher_temp: float, warmup_epochs: int,
                           epochs: int) -> np.ndarray:
    """(epochs,) DINOLoss.teacher_temp_schedule."""
    if warmup_epochs > epochs:
        raise ValueError(f"teacher temperature warm-up of {warmup_epochs} epochs does not fit in {epochs} epochs")
    return np.concatenate((np.linspace(warmup_teacher_temp, teacher_temp, warmup_epochs),
                           np.ones(epochs - warmup_epochs) * teacher_temp))


@dataclasses.dataclass(frozen=True)
class Schedules:
    """Every per-iteration value of a run: index with the global iteration `it` (0-based)."""

    lr: np.ndarray
    weight_decay: np.ndarray
    momentum: np.ndarray
    teacher_temp: np.ndarray
    freeze_last_layer: np.ndarray  # bool

    def __len__(self) -> int:
        return len(self.lr)

    def at(self, it: int) -> dict:
        """The step's hyper-parameters at iteration `it`, as Python scalars."""
        return {"lr": float(self.lr[it]), "weight_decay": float(self.weight_decay[it]),
                "momentum": float(self.momentum[it]), "teacher_temp": float(self.teacher_temp[it]),
                "freeze_last_layer": bool(self.freeze_last_layer[it])}


def schedules(cfg, niter_per_ep: int, total_batch: int) -> Schedules:
    """All schedules of a run of cfg.epochs epochs of `niter_per_ep` iterations over a total batch.

    cfg: the run's settings (train/pretrain/config.py PretrainConfig, whose defaults are main_dino.py's): epochs,
    lr, min_lr, warmup_epochs, weight_decay, weight_decay_end, momentum_teacher, warmup_teacher_temp,
    teacher_temp, warmup_teacher_temp_epochs, freeze_last_layer."""
    lr = cosine_scheduler(cfg.lr * total_batch / LR_REFERENCE_BATCH, cfg.min_lr, cfg.epochs, niter_per_ep,
                          warmup_epochs=cfg.warmup_epochs)
    wd = cosine_scheduler(cfg.weight_decay, cfg.weight_decay_end, cfg.epochs, niter_per_ep)
    momentum = cosine_scheduler(cfg.momentum_teacher, 1.0, cfg.epochs, niter_per_ep)
    temp = np.repeat(teacher_temp_per_epoch(cfg.warmup_teacher_temp, cfg.teacher_temp,
                                            cfg.warmup_teacher_temp_epochs, cfg.epochs), niter_per_ep)
    epoch = np.arange(cfg.epochs * niter_per_ep) // niter_per_ep
    return Schedules(lr, wd, momentum, temp, epoch < cfg.freeze_last_layer)
