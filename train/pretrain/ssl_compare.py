"""Self-supervised backbone against a random one: the head trained on each with the same budget, and a k-NN probe.

    python -m train.pretrain.ssl_compare --ssl runs/dino_cpu/backbone --data data/duckietown_sim --runs runs/ssl_compare \
        --json results/ssl_vs_random.json
    python -m train.pretrain.ssl_compare --ssl runs/dino_cpu/backbone --data data/duckietown_sim --runs runs/ssl_compare_e10 \
        --epochs-head 10 --json results/ssl_vs_random_e10.json      # any head-phase setting of train.run
    python -m train.make_dataset sim --out data/sim_eval --n 200 --seed 123 --resolution 240 --poses lane
    python -m train.pretrain.ssl_compare --ssl runs/dino_cpu/backbone --data data/duckietown_sim --eval-data data/sim_eval \
        --runs runs/ssl_compare_eval --json results/ssl_vs_random.json   # also scored on 200 more frames

For each backbone, `random` (DINO's initialisation with --seed: what train.run --init random starts from) and
`ssl` (--ssl, a ViT backbone directory such as train.pretrain's RUN/backbone), with --blocks blocks (default: all
of --ssl's, for both):
  1. the k-NN patch classifier on frozen features (train/pretrain/knn.py: the train split's labelled patches vote for
     each test patch), at the run's resolution;
  2. `python -m train.run --phase head --preset P --init random|SSL --blocks B --out RUNS/<random|ssl>` with the
     same seed, data and settings (a child process): the backbone stays frozen, only the head learns; its test
     metrics are RUNS/<name>/test_metrics.json (best validation epoch).
--eval-data: a second labelled dataset with the same classes whose every split, pooled, is scored by both probes
too (the k-NN still votes with --data's train split; each head run's model/ is evaluated at its resolution): the
bundled test split is 15 frames, too few to rank two close backbones.
Writes one JSON (the run record, then {"random": {...}, "ssl": {...}, "delta": ssl - random, "settings": ...})
and prints a table of test mIoU / mAcc. RUNS/random and RUNS/ssl must not exist yet (a run is never reused or
overwritten). Everything is checked before the first run starts: --ssl is a ViT backbone directory, the data,
the settings, --json (replaced only when this command wrote it). Bad input: one line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from train import run_config, steps
from train.pretrain import knn as knn_lib
from train.datasets import voc as voc_dataset
from train.datasets import loader as loader_lib
from train.run_comparison import SCORES, CompareError, head_result, train_run
from train.scoring import evaluate
from vitjax import segmenter, store
from vitjax.atomic_dir import check_output
from cli.exit_codes import EXIT_REFUSED
from cli.results_json import check_json, write_json

MODULE = "train.pretrain.ssl_compare"
NAMES = ("random", "ssl")
# train.run settings passed through to both head runs (the rest comes from --preset and the paper's defaults)
PASSTHROUGH = ("resolution", "epochs_head", "epoch_size", "batch_size", "lr_head", "head", "seed", "workers")
EVAL_SPLITS = ("train", "val", "test")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m {MODULE}", description=__doc__.split("\n")[0])
    p.add_argument("--ssl", required=True, type=Path, help="the self-supervised ViT backbone directory")
    p.add_argument("--data", required=True, type=Path, help="VOC-layout dataset directory")
    p.add_argument("--runs", required=True, type=Path, help="the two head runs go to RUNS/random and RUNS/ssl")
    p.add_argument("--eval-data", type=Path, default=None,
                   help="a second labelled dataset (same classes), every split pooled, scored by both probes too")
    p.add_argument("--json", required=True, type=Path, help="the comparison's JSON")
    p.add_argument("--preset", choices=sorted(run_config.PRESETS), default="cpu", help="train.run's (default cpu)")
    p.add_argument("--blocks", type=int, default=None, help="ViT blocks of both backbones (default: all of --ssl's)")
    run_config.add_passthrough(p, PASSTHROUGH)
    p.add_argument("--k", type=int, default=knn_lib.K, help=f"k-NN neighbours (default {knn_lib.K})")
    p.add_argument("--temperature", type=float, default=knn_lib.TEMPERATURE,
                   help=f"k-NN vote temperature (default {knn_lib.TEMPERATURE})")
    return p


def inputs_of(args) -> list[tuple[str, Path]]:
    """The inputs no output may be, contain or lie inside."""
    return [("--data", args.data), ("--ssl", args.ssl)] + ([("--eval-data", args.eval_data)] if args.eval_data else [])


def run_argv(args, name: str, blocks: int) -> list[str]:
    """train.run's command line for the head run on backbone `name`."""
    init = "random" if name == "random" else str(args.ssl)
    argv = ["--data", str(args.data), "--init", init, "--phase", "head", "--preset", args.preset,
            "--blocks", str(blocks), "--out", str(args.runs / name)]
    for key in PASSTHROUGH:
        if getattr(args, key) is not None:
            argv += [run_config.flag(key), str(getattr(args, key))]
    return argv


def check_runs(args, blocks: int) -> dict:
    """{name: RunConfig} of both head runs, resolved as train.run will; refused when a run directory exists or
    lies inside an input, or a setting is bad (nothing is created)."""
    cfgs = {}
    for name in NAMES:
        out = args.runs / name
        if out.exists():
            raise CompareError(f"--runs {args.runs}: {out} already exists; choose another --runs (runs are not reused)")
        check_output(out, overwrite=False, inputs=inputs_of(args), flag="--runs")
        argv = run_argv(args, name, blocks)
        cfgs[name] = run_config.resolve(run_config.parser("train.run's settings").parse_args(argv))
    return cfgs


def pooled_splits(data: Path, names) -> voc_dataset.Split:
    """Every split of --eval-data as one (train, val, test, in that order); its classes must be --data's."""
    theirs = voc_dataset.read_class_names(data)
    if list(theirs) != list(names):
        raise CompareError(f"--eval-data {data}: its classes {list(theirs)} differ from --data's {list(names)}")
    splits = [voc_dataset.load_split(data, s, len(names)) for s in EVAL_SPLITS if (data / s).is_dir()]
    if not splits:
        raise CompareError(f"--eval-data {data}: no split ({', '.join(EVAL_SPLITS)}) in it")
    return voc_dataset.Split("+".join(s.name for s in splits), sum((s.images for s in splits), ()),
                             sum((s.labels for s in splits), ()), sum((s.files for s in splits), ()))


def head_on(run_dir: Path, split, resolution: int, loader) -> dict:
    """The head run's model/ scored on `split` at `resolution` (train.evaluate's scores)."""
    model = segmenter.load(run_dir)
    scores = evaluate(model.params, model.config, split, resolution, loader, steps.Placement.create(1))
    return {k: scores[k] for k in SCORES}


def _delta(entry: dict) -> dict:
    """ssl - random of mIoU and mAcc for both probes of `entry` ({"random": {"head", "knn"}, "ssl": ...})."""
    return {part: {k: entry["ssl"][part][k] - entry["random"][part][k] for k in ("miou", "macc")}
            for part in ("head", "knn")}


def _entry(result: dict) -> dict:
    return {k: result[k] for k in (*SCORES, "train_patches", "seconds") if k in result}


def pretraining_record(backbone_dir: Path) -> dict | None:
    """What made --ssl, when it is train.pretrain's RUN/backbone: RUN/config.json's settings, and per epoch the
    loss, teacher temperature and momentum and its time from RUN/metrics.jsonl; None otherwise."""
    run = backbone_dir.parent
    try:
        settings = json.loads((run / "config.json").read_text())
        epochs = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    except (OSError, ValueError):
        return None
    keep = ("epoch", "loss", "teacher_temp", "momentum", "lr", "step_s")
    return {"run": str(run), "settings": settings, "epochs": [{k: e[k] for k in keep if k in e} for e in epochs],
            "seconds": round(sum(e.get("step_s", 0.0) for e in epochs) * settings.get("epoch_size", 0)
                             / max(settings.get("batch_size", 1), 1), 1) if settings.get("epoch_size") else None}


def report_table(report: dict) -> str:
    lines = [f"{'backbone':<8} {'head mIoU':>9} {'head mAcc':>9} {'k-NN mIoU':>9} {'k-NN mAcc':>9}"]
    for name in (*NAMES, "delta"):
        r = report[name]
        head, knn = r["head"], r["knn"]
        lines.append(f"{name:<8} {head['miou']:>9.4f} {head['macc']:>9.4f} {knn['miou']:>9.4f} {knn['macc']:>9.4f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    inputs = inputs_of(args)
    try:
        if not args.ssl.is_dir():
            raise CompareError(f"--ssl {args.ssl}: no such directory (a ViT backbone directory, e.g. "
                               "train.pretrain's RUN/backbone)")
        store.read_record(args.ssl, store.BACKBONE)  # "... is not a vitjax backbone directory" before any work
        ssl_params, ssl_config, _ = knn_lib.load_backbone(str(args.ssl), args.blocks, 0)
        blocks = ssl_config.depth
        check_json(args.json, MODULE, inputs)
        cfgs = check_runs(args, blocks)
        resolution, seed = cfgs["random"].resolution, cfgs["random"].seed
        names, train, test = knn_lib.load_data(args.data, "test")
        extra = pooled_splits(args.eval_data, names) if args.eval_data else None
        backbone = {"random": knn_lib.random_backbone(seed, blocks), "ssl": (ssl_params, ssl_config)}
        loader = loader_lib.Loader(cfgs["random"].workers)
        try:  # the probes first: seconds, and a bad --k is refused before any training
            knn = {name: knn_lib.probe(*backbone[name], train, test, resolution, len(names), loader, k=args.k,
                                       temperature=args.temperature) for name in NAMES}
            knn_extra = {} if extra is None else {
                name: knn_lib.probe(*backbone[name], train, extra, resolution, len(names), loader, k=args.k,
                                    temperature=args.temperature) for name in NAMES}
        finally:
            loader.close()
        for name in NAMES:
            print(f"k-NN {name}: mIoU {knn[name]['miou']:.4f} mAcc {knn[name]['macc']:.4f}", file=sys.stderr)
        head = {}
        for name in NAMES:
            code = train_run(run_argv(args, name, blocks))
            if code:
                raise CompareError(f"the head run on the {name} backbone ({args.runs / name}) stopped with exit "
                                   f"code {code} (its error is above)")
            head[name] = head_result(args.runs / name)
        head_extra = {}
        if extra:
            loader = loader_lib.Loader(cfgs["random"].workers)
            try:
                head_extra = {name: head_on(args.runs / name, extra, resolution, loader) for name in NAMES}
            finally:
                loader.close()
        report = {"ssl_backbone": str(args.ssl), "pretraining": pretraining_record(args.ssl),
                  "data": str(args.data), "runs": str(args.runs),
                  "settings": {k: v for k, v in run_config.trained_with(cfgs["random"]).items() if k != "init"}
                  | {"k": args.k, "temperature": args.temperature, "knn_reference": "train", "scored": "test"}}
        for name in NAMES:
            report[name] = {"init": cfgs[name].init, "run": str(args.runs / name), "head": head[name],
                            "knn": _entry(knn[name])}
            if extra:
                report[name]["eval_data"] = {"head": head_extra[name], "knn": _entry(knn_extra[name])}
        report["delta"] = _delta(report)
        if extra:
            report["eval_data"] = {"data": str(args.eval_data), "splits": extra.name, "images": len(extra)}
            report["delta"]["eval_data"] = _delta({name: report[name]["eval_data"] for name in NAMES})
        write_json(args.json, report, MODULE, argv, inputs)
    except (ValueError, store.CheckpointFormatError) as e:  # CompareError, ConfigError, DatasetError, ProbeError
        print(f"ssl_compare: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except OSError as e:  # storage: an unreadable input, a full disk
        print(f"ssl_compare: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"test split of {args.data}: ViT blocks {blocks}, resolution {resolution}, head phase only "
          f"(epochs {cfgs['random'].epochs_head} x {cfgs['random'].epoch_size} images); k-NN k {args.k}")
    print(report_table(report))
    if args.eval_data:
        ev = report["eval_data"]
        print(f"--eval-data {args.eval_data} ({ev['images']} images, {ev['splits']}):")
        print(report_table({n: report[n]["eval_data"] for n in (*NAMES, "delta")}))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
