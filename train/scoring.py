"""A trained segmenter's scores on a split, and a run's training time: what train.evaluate, train.run and the
comparisons report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from train import steps
from vitjax import metrics


def evaluate(params, config, split, resolution: int, loader, place, batch_size: int = 1, eval_step=None,
             keep: int = 0, execution=None):
    """Scores over every patch of `split` at `resolution`: {"macc", "miou", "f1", "acc", "loss", "patches",
    "iou_per_class"} (None for a class neither in the masks nor predicted).

    With keep > 0 also returns the first `keep` (image, truth, prediction) triples (for predictions.png).
    """
    eval_step = eval_step or steps.make_eval_step(config, execution)
    c = config.head.num_classes
    cm, total, count, shown = np.zeros((c, c), np.int64), 0.0, 0, []
    for images, labels in loader.eval_batches(split, resolution, batch_size):
        out = eval_step(params, *place.batch(images, labels))
        cm += place.fetch(out["cm"]).astype(np.int64)
        total += float(place.fetch(out["nll"]))
        count += int(place.fetch(out["count"]))
        if len(shown) < keep:
            shown += list(zip(images, labels, place.fetch(out["pred"])))[: keep - len(shown)]
    iou = [None if v != v else v for v in metrics.per_class(cm)["iou"]]  # NaN (absent class) -> None: valid JSON
    result = metrics.scores(cm) | {"loss": total / max(count, 1), "patches": int(cm.sum()), "iou_per_class": iou}
    return (result, shown) if keep else result


def training_time(run: Path) -> dict | None:
    """{"seconds", "epochs", "head_step_s", "finetune_step_s"} of the run from RUN/metrics.jsonl (train and
    validation time of every epoch, median step times); None when the run has no readable metrics."""
    try:
        records = [json.loads(line) for line in (Path(run) / "metrics.jsonl").read_text().splitlines() if line]
        steps_by_phase = {p: sorted(r["step_s"] for r in records if r["phase"] == p) for p in ("head", "finetune")}
        return {"seconds": round(sum(r["epoch_s"] for r in records), 1), "epochs": len(records)} | {
            f"{p}_step_s": round(v[len(v) // 2], 4) for p, v in steps_by_phase.items() if v}
    except (OSError, ValueError, KeyError, TypeError):
        return None
