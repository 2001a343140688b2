"""The settings of a training run: CLI flags, the CPU preset, and RUN/config.json (what --resume reads back).

Defaults are the paper's recipe; `--preset cpu` changes only the defaults of flags not given explicitly.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

PAPER = {
    "init": None, "blocks": None, "phase": "both", "head": "mlp", "epochs_head": 200, "epochs_finetune": 200,
    "epoch_size": 1000, "batch_size": 1, "resolution": 480, "lr_head": 1e-3, "lr_finetune": 1e-4, "seed": 0,
    "workers": 4,
}
# Trains on the bundled simulator dataset in a few minutes on a small CPU (3 blocks at 128x128: ~40 ms per head
# step, ~250 ms per finetune step on 2 busy cores).
PRESETS = {
    "cpu": {"resolution": 128, "blocks": 3, "epochs_head": 5, "epochs_finetune": 2, "epoch_size": 200},
}
RESUMABLE = ("data", "workers")  # flags --resume may change; everything else comes from config.json
INFO_KEYS = ("model", "versions")  # written to config.json for the record, not settings


class ConfigError(ValueError):
    """A bad combination of flags; the message is one line."""


@dataclasses.dataclass(frozen=True)
class RunConfig:
    data: str
    out: str
    init: str
    blocks: int | None
    phase: str
    head: str
    epochs_head: int
    epochs_finetune: int
    epoch_size: int
    batch_size: int
    resolution: int
    lr_head: float
    lr_finetune: float
    seed: int
    workers: int
    preset: str | None = None

    @property
    def phases(self) -> tuple[str, ...]:
        return ("head", "finetune") if self.phase == "both" else (self.phase,)

    def epochs(self, phase: str) -> int:
        return self.epochs_head if phase == "head" else self.epochs_finetune

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def parser(doc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.run", description=doc.split("\n")[0])
    p.add_argument("--data", type=str, help="VOC-layout dataset directory")
    p.add_argument("--init", type=str, help="backbone dir (python -m convert.dino_to_flax), a run dir, or random")
    p.add_argument("--blocks", type=int, help="keep the first N backbone blocks (default: all)")
    p.add_argument("--phase", choices=("head", "finetune", "both"), help="default both: head, then finetune")
    p.add_argument("--head", choices=("mlp", "linear"), help="default mlp (384-200-100-C)")
    p.add_argument("--epochs-head", type=int, help="default 200")
    p.add_argument("--epochs-finetune", type=int, help="default 200")
    p.add_argument("--epoch-size", type=int, help="images per epoch, drawn with replacement (default 1000)")
    p.add_argument("--batch-size", type=int, help="default 1; split over the devices when divisible")
    p.add_argument("--resolution", type=int, help="square training input, a multiple of 8 (default 480)")
    p.add_argument("--lr-head", type=float, help="Adam, default 1e-3")
    p.add_argument("--lr-finetune", type=float, help="AdamW (weight decay 0.01), default 1e-4")
    p.add_argument("--seed", type=int, help="default 0: init, data order and augmentations")
    p.add_argument("--workers", type=int, help="host threads preparing batches (default 4)")
    p.add_argument("--preset", choices=sorted(PRESETS),
                   help="cpu: 128x128, 3 blocks, 5 + 2 epochs of 200 images (flags given explicitly win)")
    p.add_argument("--out", required=True, type=str, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    p.add_argument("--kill-at-step", type=int, default=None, help=argparse.SUPPRESS)  # tests: SIGKILL itself
    return p


def resolve(args: argparse.Namespace) -> RunConfig:
    """Flags -> RunConfig: from config.json with --resume, else explicit flags > preset > paper defaults."""
    out = Path(args.out)
    given = {k: v for k, v in vars(args).items() if v is not None and k in PAPER | {"data": 0, "preset": 0}}
    if args.resume:
        path = out / "config.json"
        if not path.is_file():
            raise ConfigError(f"--resume: {path} does not exist (nothing to resume)")
        extra = sorted(set(given) - set(RESUMABLE))
        if extra:
            flags = ", ".join("--" + k.replace("_", "-") for k in extra)
            raise ConfigError(f"--resume takes its settings from {path}; do not pass {flags}")
        saved = {k: v for k, v in json.loads(path.read_text()).items() if k not in INFO_KEYS}
        saved |= {k: given[k] for k in RESUMABLE if k in given}
        return RunConfig(**saved)
    if (out / "config.json").exists():
        raise ConfigError(f"--out {out} already holds a run; pass --resume to continue it or choose another --out")
    if "data" not in given or "init" not in given:
        raise ConfigError("--data and --init are required (or --resume with an existing --out)")
    settings = dict(PAPER) | PRESETS.get(args.preset, {}) | given
    cfg = RunConfig(out=str(out), **{k: v for k, v in settings.items() if k != "out"})
    for name in ("epochs_head", "epochs_finetune"):
        if getattr(cfg, name) < 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be >= 0")
    if any(cfg.epochs(p) == 0 for p in cfg.phases):
        raise ConfigError(f"--phase {cfg.phase} needs at least one epoch per phase")
    if cfg.epoch_size < cfg.batch_size or cfg.batch_size < 1:
        raise ConfigError(f"--epoch-size {cfg.epoch_size} must be >= --batch-size {cfg.batch_size} >= 1")
    if cfg.blocks is not None and not 1 <= cfg.blocks <= 12:
        raise ConfigError(f"--blocks must be 1..12, got {cfg.blocks}")
    return cfg


def write(cfg: RunConfig, info: dict) -> None:
    """RUN/config.json: the settings, plus `info` ({"model": ..., "versions": ...}) for the record."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg.to_json() | info, indent=2) + "\n")
