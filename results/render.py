"""Render the README's tables (and the sentences that quote their numbers) from the JSON files in results/.

    python -m results.render            # rewrite README.md between its <!-- results:NAME --> markers
    python -m results.render --check    # exit 1, one line naming the first block that differs

Only what lies between `<!-- results:NAME -->` and `<!-- /results:NAME -->` is generated; everything else in
the README is left as written. Blocks and their sources:

    parity       results/parity.json         python -m convert.parity_report --json results/parity.json
    closed-loop  results/closed_loop/*.json  python -m nav.evaluate ... --json results/closed_loop/NAME.json
    closed-loop-layouts  results/closed_loop/layouts/*.json  bash results/closed_loop.sh layouts ROW
    bench        results/bench*.json, results/quality/  python -m nav.bench ... --json results/bench.json (results/table_i.py)
    bench-notes  the same, results/bf16_agreement.json        python -m train.evaluate ... --compute-dtype bfloat16
    train-steps  results/train_steps.json    python -m train.bench_steps ... --json results/train_steps.json
    sim-preset   results/sim_preset.json     python -m train.evaluate --run runs/sim --data data/sim_3000 ... --json
    sim-hard-preset  results/sim_hard_preset.json  python -m train.evaluate --run runs/sim_hard --data data/sim_hard ...
    heldout-perception  results/quality/heldout_hard_*.json  python -m train.evaluate --run RUN --data data/sim_heldout_hard_eval ...
    ssl          results/ssl_vs_random.json  python -m train.pretrain.ssl_compare --ssl RUN/backbone ... --json
    bf16-training  results/bf16_training.json  python -m train.dtype_compare ... --json results/bf16_training.json
    profile      results/profile_step.json   python -m nav.bench.profile_step ... --json results/profile_step.json
                 (+ results/profile_step_ffi.json and profile_step_bf16_ffi.json: the same with --ffi, and with
                 --bf16 --ffi, where they exist)
    profile-cnn  results/profile_cnn.json    python -m nav.bench.profile_cnn ... --json results/profile_cnn.json
    multiprocess results/multiprocess.json   python -m train.bench_processes --json results/multiprocess.json
    pretrain-recipe  results/pretrain_recipe.json  python -m train.bench_recipe --preset dino-vits8 --json ...
    runtimes     results/runtimes.json       python -m nav.bench.runtimes ... --json results/runtimes.json

results/paper.json holds the paper's own numbers that the tables print beside ours. Standard library only: the
renderer reads JSON and writes text, so it runs (and the README test passes) without jax or torch.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import textwrap
from pathlib import Path

from results import formats
from results.formats import ResultsError, describe, load, origin, paper_number, rate, sci, span  # noqa: F401
from nav.closedloop import aido_metrics
from results.profiles import profile, profile_cnn
from results.table_i import bench, bench_notes

RESULTS = Path(__file__).resolve().parent
README = RESULTS.parent / "README.md"
MARKER = re.compile(r"<!-- results:(?P<name>[a-z0-9-]+) -->\n(?P<body>.*?)<!-- /results:(?P=name) -->", re.S)

WIDTH = 115  # the README's prose line length; table rows are never wrapped

# ---- blocks ----

def parity(results: Path) -> str:
    rep = load(results, "parity.json")
    sizes = list(dict.fromkeys(tuple(r["size"]) for r in rep["vit"]))
    depths = sorted({r["depth"] for r in rep["vit"]})
    cell = {(r["depth"], tuple(r["size"])): f"{sci(r['tokens'])} / {sci(r['attention'])}" for r in rep["vit"]}
    head = [f"{h}x{w}" for h, w in sizes]
    lines = [f"Measured with `python -m convert.parity_report` on a {describe(rep['machine'])} ({rep['dtype']} on "
             f"{rep['device'].split(':')[0].upper()}; the test log prints the same table). "
             + origin({"parity.json": rep}), "",
             "| depth | " + " | ".join([head[0] + " tokens / attn"] + head[1:]) + " |",
             "|" + "---|" * (len(sizes) + 1)]
    lines += [f"| {d:<2d} | " + " | ".join(cell.get((d, s), "-") for s in sizes) + " |" for d in depths]
    b, pe = rep["bounds"], rep["pos_embed"]
    errs = [g["vs_torch_float32"] for g in pe]
    grids = [f"{g['grid'][0]}x{g['grid'][1]}" for g in pe]
    lines += ["", "(max abs difference of the tokens after the final norm / of the last block's attention; bounds "
              f"{sci(b['tokens'], 0)} / {sci(b['attention'], 0)}.)",
              "DINO's position-embedding resize (bicubic, `scale_factor=(gh+0.1)/28`) is reproduced in JAX to within",
              f"{sci(min(errs), 0)}..{sci(max(errs), 0)} of torch's float32 result for {grids[0]}..{grids[-1]} "
              "grids; `jax.image.resize` is not the same operation."]
    return "\n".join(lines)


def _paper_loop(paper: dict, model: str, resolution: int) -> str:
    for p in paper["table_ii"]:
        if model.startswith(p["model"]) and p["resolution"] in (None, resolution):
            return f"{p['outer'][0]} / {p['outer'][1]}, {p['inner'][0]} / {p['inner'][1]}"
    return "-"


def _paper_obstacles(paper: dict, model: str, resolution: int) -> str:
    p = next((p for p in paper["table_iii"] if model.startswith(p["model"]) and p["resolution"] == resolution), None)
    return f"{p['minor']} / {p['major']}" if p else "-"


def _loop_cell(run: dict, max_seconds: float) -> str:
    counts = f"{run['minor']} / {run['major']}"
    if run.get("completed") is not None and run["completed"] < run["target"]:
        laps = "lap" if run["target"] == 1 else "laps"
        return f"{run['completed']} of {run['target']} {laps} in {max_seconds * run['target']:.0f} s: {counts}"
    return counts


# Row order within a table: the yardstick first, then the learned drivers, then the classical baselines.
DRIVER_ORDER = ("privileged", "labels", "vit-", "dt-core", "dt-core-agent", "hsv")
BASELINE_NAMES = {"dt-core": "dt-core lane follower", "dt-core-agent": "dt-core lane follower, agent.yaml",
                  "labels (ground)": "simulator labels (perfect perception), ground controller",
                  "labels (proportional)": "simulator labels (perfect perception), proportional controller"}


def ground_round(params: dict) -> int:
    """The round of the ground controller's parameters a record holds: 4 turning in place when stopped (cf0c948),
    3 with the swept arc on (737c61d), 2 with the curve slow-down (84cf0bc), else 1 (df930f5)."""
    if params.get("turn_stopped"):
        return 4
    return 3 if params.get("swept") else 2 if "curve_slow" in params else 1


def _driver(name: str, rec: dict) -> tuple[tuple, str]:
    """(sort key, the driver's name in the table) of one closed-loop record; a ResultsError names a file that
    lacks what the table needs."""
    try:
        model, res = rec["model"], rec["resolution"]
        for r in rec["runs"]:
            _ = r["direction"], r["minor"], r["major"], r["target"], r["progress_m"]
            _ = [(lap["time"], lap["mean_abs_dist"]) for lap in r["laps"]]
        _ = rec["scene"], rec["map"], rec["max_seconds"]
    except (KeyError, TypeError) as e:
        raise ResultsError(f"results/{name} lacks {e} (write it with python -m nav.evaluate --json)") from None
    if model.startswith("privileged"):
        offset = rec.get("offset_m") or 0.0
        return (0, offset != 0, -offset), "privileged (true pose)" + (f", {offset * 100:+.0f} cm" if offset else "")
    form = (rec.get("controller") or {}).get("form", "proportional")
    # the ground form: which frozen round of its parameters (vitjax/ground_control.py GroundParams)
    rounds = f" (round {ground_round(rec['controller'].get('ground') or {})})" if form == "ground" else ""
    speed = rec.get("speed")
    at = ("" if speed is None else f", v {speed:.2f}") + (", fisheye camera" if rec.get("distortion") else "") \
        + (", randomised light and textures" if rec.get("domain_rand") else "")
    if model.startswith("vit-"):
        dtype = rec.get("compute_dtype") or "float32"
        kernel = " + attention kernel" if rec.get("attention") == "ffi" else ""  # --attention ffi (or auto's pick)
        label = f"ViT-{model[4:]} {'bf16' if dtype == 'bfloat16' else 'f32'}{kernel}, `{rec.get('source', '?')}`"
        label += "" if form == "proportional" else f", {form} controller{rounds}"
        rank = DRIVER_ORDER.index("vit-")
        return (rank, int(model[4:]), res or 0, dtype, rec.get("source") or "", form, rounds, speed or 0, at), \
            label + at
    rank = next((i for i, prefix in enumerate(DRIVER_ORDER) if model == prefix or model.startswith(prefix + " ")),
                len(DRIVER_ORDER))
    label = BASELINE_NAMES.get(model, model.replace("hsv", "HSV lines + our controller")) + rounds
    return (rank, model, rounds, speed or 0, at), label + at


# Within a driver: the training maps, then the held-out ones (nav/evaluate.py SCENES, HELD_OUT), then others.
MAP_ORDER = ("vitjax_loop", "vitjax_obstacles", "vitjax_heldout", "vitjax_heldout_obstacles")
TABLES = {"lane": ("Table II, lane following", _paper_loop, "paper (Table II) outer, inner"),
          "obstacles": ("Table III, obstacle avoidance", _paper_obstacles, "paper (Table III)")}


def closed_loop(results: Path) -> str:
    """Tables II (lane scene) and III (obstacles): one row per results/closed_loop/*.json, every file shown."""
    folder = results / "closed_loop"
    files = sorted(folder.glob("*.json"))
    if not files:
        raise ResultsError(f"{folder} has no results")
    paper = load(results, "paper.json")
    records = {f"closed_loop/{p.name}": load(results, f"closed_loop/{p.name}") for p in files}
    rows: dict[str, list] = {}
    for name, rec in records.items():
        key, label = _driver(name, rec)
        if rec["scene"] not in TABLES:
            raise ResultsError(f"results/{name}: scene {rec['scene']!r} has no table (known: {', '.join(TABLES)})")
        rows.setdefault(rec["scene"], []).append((key, rec["map"], label, rec))
    lines = []
    for scene, (title, theirs, paper_head) in TABLES.items():
        if scene not in rows:
            continue
        lines += ([""] if lines else []) + [
            f"{title} (`--scene {scene}`), minor / major, laps driven in parentheses; m/s: mean speed along the "
            "road, dev cm: mean |distance| from the painted lane centre (AIDO's metrics, "
            "nav/closedloop/aido_metrics.py); causes: the infractions' causes perception / control / "
            "dynamics-latency / harness where the row was run with --incidents (nav/closedloop/incidents.py):", "",
            f"| driver | input | camera | map | outer | inner | total | m/s | dev cm | causes p / c / l / h | "
            f"policy ms / hold frames (fixed: --latency-frames) | {paper_head} |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        order = lambda r: (r[0], MAP_ORDER.index(r[1]) if r[1] in MAP_ORDER else len(MAP_ORDER), r[1])
        for key, map_name, label, rec in sorted(rows[scene], key=order):
            runs = {r["direction"]: r for r in rec["runs"]}
            ms = [r["policy_s"] * 1e3 for r in rec["runs"] if r.get("policy_s") is not None]
            hold = [r["hold_frames"] for r in rec["runs"] if r.get("hold_frames") is not None]
            timing = f"{span(min(ms), max(ms), '.0f')} / {span(min(hold), max(hold), '.0f')}" if ms and hold else "-"
            timing += " (fixed)" if rec.get("latency_frames") and timing != "-" else ""  # --latency-frames N
            cells = [f"{_loop_cell(runs[d], rec['max_seconds'])} ({runs[d]['target']})" if d in runs else "-"
                     for d in ("outer", "inner")]
            total = f"{sum(r['minor'] for r in rec['runs'])} / {sum(r['major'] for r in rec['runs'])}"
            res = "-" if rec["resolution"] is None else rec["resolution"]
            camera = "x".join(map(str, rec.get("sim_resolution") or ())) or "-"
            aido = aido_metrics.table_metrics(rec)
            speed = "-" if aido["mean_speed_mps"] is None else f"{aido['mean_speed_mps']:.3f}"
            dev = "-" if aido["mean_abs_dev_m"] is None else f"{aido['mean_abs_dev_m'] * 100:.1f}"
            causes = rec.get("incident_causes")
            # written in incidents.CAUSES order: perception, control, dynamics/latency, harness
            causes = " / ".join(str(v) for v in causes.values()) if isinstance(causes, dict) else "-"
            lines.append(f"| {label} | {res} | {camera} | {map_name} | {cells[0]} | {cells[1]} | {total} | {speed} | "
                         f"{dev} | {causes} | {timing} | {theirs(paper, rec['model'], rec['resolution'])} |")
    return "\n".join(lines + ["", origin(records)])


def closed_loop_layouts(results: Path) -> str:
    """Random obstacle layouts (nav.evaluate --layout random --seed K): one row per driver and map, every seed's
    minor / major, from results/closed_loop/layouts/*.json."""
    folder = results / "closed_loop" / "layouts"
    files = sorted(folder.glob("*.json"))
    if not files:
        raise ResultsError(f"{folder} has no results")
    records = {f"closed_loop/layouts/{p.name}": load(results, f"closed_loop/layouts/{p.name}") for p in files}
    rows: dict[tuple, list] = {}
    for name, rec in records.items():
        key, label = _driver(name, rec)
        if not isinstance(rec.get("layout"), dict) or "seed" not in rec["layout"]:
            raise ResultsError(f"results/{name} has no layout (write it with nav.evaluate --layout random --seed K)")
        rows.setdefault((key, label, rec["map"]), []).append(rec)
    lines = ["Random layouts (`--layout random --seed K`, obstacles scene, five loops each), minor / major per "
             "seed:", "", "| driver | map | seeds | minor / major per seed | total | m/s | dev cm |",
             "|---|---|---|---|---|---|---|"]
    for (_, label, map_name), recs in sorted(rows.items(), key=lambda r: (r[0][0], r[0][2])):
        recs = sorted(recs, key=lambda r: r["layout"]["seed"])
        cells = [f"{r['layout']['seed']}: {sum(x['minor'] for x in r['runs'])} / {sum(x['major'] for x in r['runs'])}"
                 for r in recs]
        minor = sum(x["minor"] for r in recs for x in r["runs"])
        major = sum(x["major"] for r in recs for x in r["runs"])
        merged = aido_metrics.table_metrics({"runs": [x for r in recs for x in r["runs"]]})
        speed = "-" if merged["mean_speed_mps"] is None else f"{merged['mean_speed_mps']:.3f}"
        dev = "-" if merged["mean_abs_dev_m"] is None else f"{merged['mean_abs_dev_m'] * 100:.1f}"
        lines.append(f"| {label} | {map_name} | {len(recs)} | {', '.join(cells)} | {minor} / {major} | {speed} | "
                     f"{dev} |")
    return "\n".join(lines + ["", origin(records)])


def _range(p: dict, key: str) -> str:
    """'1.42x (1.38-1.47)' for a paired ratio with its min-max over rounds, '1.42x' without."""
    if f"{key}_min" in p:
        return f"{p[key]:.2f}x ({span(p[key + '_min'], p[key + '_max'], '.2f')})"
    return f"{p[key]:.2f}x"


def train_steps(results: Path) -> str:
    rec = load(results, "train_steps.json")
    out = []
    rounds = f" over {rec['rounds']} rounds" if rec.get("rounds") else ""
    for row in rec["rows"]:
        ph = row["phases"]
        parts = []
        for phase, name in (("head", "head phase"), ("finetune", "full finetune")):
            if phase not in ph:
                continue
            p = ph[phase]
            text = f"{name} {p['vitjax_patches_per_s']:,.0f}"
            if "torch_patches_per_s" in p:
                text += f" vs {p['torch_patches_per_s']:,.0f} patches/s ({_range(p, 'ratio')}"
            else:
                text += " patches/s ("
            if phase == "finetune":
                text += f"{'; ' if 'ratio' in p else ''}{row['patches'] / p['vitjax_patches_per_s']:.1f} s per step"
            if "vitjax_bf16_patches_per_s" in p:
                text += (f"; bf16 {p['vitjax_bf16_patches_per_s']:,.0f} patches/s, {_range(p, 'bf16_over_f32')} "
                         "float32's speed")
            parts.append(text + ")")
        out.append(f"Training steps at {row['resolution']}, {rec['blocks']} blocks, batch {rec['batch_size']} "
                   "(`train.bench_steps --torch`, same process and threads; PyTorch = reference ViT + head, Adam / "
                   f"AdamW; ratios > 1: vitjax faster, paired{rounds}): {', '.join(parts)}.")
    return (" ".join(out) + f" Measured on a {describe(rec['machine'])}. " + origin({"train_steps.json": rec}))


def multiprocess(results: Path) -> str:
    """The README's multi-process throughput sentence: 1 process x N devices against 2 x N/2 (CPU, loopback)."""
    rec = load(results, "multiprocess.json")
    try:
        one, two = rec["rows"]
        text = (f"Throughput per device on {rec['devices']} simulated CPU devices (`train.bench_processes`: "
                f"train.pretrain's tiny loopback configuration, total batch {rec['batch_size']}): 1 process x "
                f"{one['devices_per_process']} devices {one['steps_per_s_per_device']:.3f} steps/s per device, "
                f"{two['processes']} processes x {two['devices_per_process']} devices (gloo over 127.0.0.1) "
                f"{two['steps_per_s_per_device']:.3f}, {rec['ratio']:.0%} of one process's.")
    except (KeyError, ValueError, TypeError) as e:
        raise ResultsError(f"results/multiprocess.json lacks {e} (write it with python -m train.bench_processes "
                           "--json)") from None
    return text + f" Measured on a {describe(rec['machine'])}. " + origin({"multiprocess.json": rec})


def pretrain_recipe(results: Path) -> str:
    """The README's sentence on a pretraining preset's throughput per device (train.bench_recipe)."""
    rec = load(results, "pretrain_recipe.json")
    try:
        per_batch = rec["preset_batch_size"] / rec["images_per_s"]  # s: one device alone through one total batch
        text = (f"`--preset {rec['preset']}` on one device of this CPU (`train.bench_recipe`, {rec['batch_size']} "
                f"images a step in place of the preset's total of {rec['preset_batch_size']}): "
                f"{rec['images_per_s']:.2f} images/s, {rec['step_s']:.1f} s a step; one device alone would take "
                f"{per_batch / 60:.0f} min for one total batch of {rec['preset_batch_size']}.")
    except (KeyError, ValueError, TypeError, ZeroDivisionError) as e:
        raise ResultsError(f"results/pretrain_recipe.json lacks {e} (write it with python -m train.bench_recipe "
                           "--json)") from None
    return text + f" Measured on a {describe(rec['machine'])}. " + origin({"pretrain_recipe.json": rec})


RUNTIME_NAMES = {"onnxruntime": "ONNX Runtime", "openvino-f32": "OpenVINO f32", "openvino": "OpenVINO default"}


def runtimes(results: Path) -> str:
    """The README's table of nav.run --runtime against the same runtime in the benchmark's pipeline."""
    rec = load(results, "runtimes.json")
    lines = ["| model | input | runtime | benchmark pipeline im/s | `nav.run --runtime` im/s | ratio (min-max) |",
             "|---|---|---|---|---|---|"]
    for row in rec["rows"]:
        for runtime, name in RUNTIME_NAMES.items():
            cell = row[runtime]
            if "error" in cell:
                lines.append(f"| ViT {row['depth']} | {row['resolution']} | {name} | failed: {cell['error']} | - | - |")
                continue
            lo, hi = cell["ratio_range"]
            lines.append(f"| ViT {row['depth']} | {row['resolution']} | {name} ({cell['precision']}) | "
                         f"{rate(cell['peer_images_per_s'])} | {rate(cell['navrun_images_per_s'])} | "
                         f"{cell['ratio']:.2f} ({span(lo, hi, '.2f')}) |")
    head = (f"`nav.run --runtime` beside the same runtime in the benchmark's own pipeline (`nav.bench.runtimes`, "
            f"paired over {rec['reps']} rounds; ratio > 1: nav.run's pipeline faster). Measured on a "
            f"{describe(rec['machine'])}. " + origin({"runtimes.json": rec}))
    return "\n".join([head, ""] + lines)


def sim_preset(results: Path) -> str:
    """The closed-loop driver's recipe: training time and test scores of the --preset sim run."""
    return _preset_run(results, "sim_preset.json")


def sim_hard_preset(results: Path) -> str:
    """The same recipe on the hard cases' frames (make_dataset sim --poses hard --dress-objects)."""
    return _preset_run(results, "sim_hard_preset.json")


HELD_OUT_PERCEPTION = ("quality/heldout_hard_sim.json", "quality/heldout_hard_sim_hard.json")


def heldout_perception(results: Path) -> str:
    """Both drivers' class maps scored on frames of the held-out obstacle map (never trained on) in the hard poses."""
    recs = {name: load(results, name) for name in HELD_OUT_PERCEPTION}
    lines = ["| run | frames | mIoU | mAcc | " + " | ".join(
        f"IoU {n}" for n in recs[HELD_OUT_PERCEPTION[0]]["class_names"] if n != "hand") + " |"]
    lines.append("|---|---|---|---|" + "---|" * (len(lines[0].split("|")) - 6))
    for rec in recs.values():
        row = rec["results"][str(rec["train_resolution"])]
        ious = [f"{v:.2f}" for n, v in zip(rec["class_names"], row["iou_per_class"]) if n != "hand"]
        lines.append(f"| `{rec['run']}` | {row['patches'] // 900} | {row['miou']:.3f} | "
                     f"{row['macc']:.3f} | " + " | ".join(ious) + " |")
    first = recs[HELD_OUT_PERCEPTION[0]]
    return "\n".join([f"Scored at 240 on `{first['data']}` ({first['split']} split; `make_dataset sim --maps "
                      "vitjax_heldout_obstacles --poses hard`, the commands above), on a "
                      f"{describe(first['machine'])}:", ""] + lines + ["", origin(recs)])


def _preset_run(results: Path, file: str) -> str:
    rec = load(results, file)
    try:
        t, names, rows = rec["training"], rec["class_names"], rec["results"]
        parts = []
        for res, row in sorted(rows.items(), key=lambda kv: int(kv[0])):
            ious = ", ".join(f"{n} {v:.2f}" for n, v in zip(names, row["iou_per_class"]) if v is not None)
            parts.append(f"at {res}: mIoU {row['miou']:.3f}, mAcc {row['macc']:.3f} (IoU {ious})")
        minutes = t["seconds"] / 60
    except (KeyError, TypeError, ValueError) as e:
        raise ResultsError(f"results/{file} lacks {e} (write it with python -m train.evaluate --json)") from None
    return (f"`--preset sim` trained `{rec['run']}` on `{rec['data']}` in {minutes:.0f} minutes on a "
            f"{describe(rec['machine'])} ({t['epochs']} epochs; median step {t['head_step_s'] * 1e3:.0f} ms head, "
            f"{t['finetune_step_s'] * 1e3:.0f} ms finetune). On its {rec['split']} split, " + "; ".join(parts)
            + ". " + origin({file: rec}))


# DataAugmentationDINO's colour settings; a run that changed them says which
DINO_COLOUR = {"p_jitter": 0.8, "brightness": 0.4, "contrast": 0.4, "saturation": 0.2, "hue": 0.1, "p_grayscale": 0.2,
               "p_solarize": 0.2}


def _colour(settings: dict) -> str:
    changed = [f"{k.replace('_', ' ')} {settings[k]:g}" for k, v in DINO_COLOUR.items() if settings.get(k, v) != v]
    return f"; colour augmentation changed from DINO's: {', '.join(changed)}" if changed else ""


def _method(p: dict) -> str:
    """DINO, or iBOT (DINO + the masked patch loss) with its weight and masks."""
    if not p.get("patch_loss_weight"):
        return "DINO"
    lo, hi = p["mask_ratio"]
    return (f"iBOT (DINO + masked patch loss, weight {p['patch_loss_weight']:g}, {p['mask_prob']:g} of the global "
            f"crops masked, {lo:g}-{hi:g} of their patches)")


def ssl(results: Path) -> str:
    """The self-supervised backbone against a random one (train.pretrain.ssl_compare), with what pretrained it."""
    rec = load(results, "ssl_vs_random.json")
    pre, st = rec.get("pretraining") or {}, rec["settings"]
    lines = []
    method = "self-supervised"
    if pre:
        p = pre["settings"]
        last = pre["epochs"][-1]
        method = _method(p)
        lines.append(f"Pretrained with `train.pretrain --preset cpu`, {method}: {p['blocks']} blocks, "
                     f"{p['global_size']} px global and {p['local_crops_number']} x {p['local_size']} px local crops, "
                     f"out_dim {p['out_dim']}, batch {p['batch_size']}, lr {p['lr']:g} for a batch of 256, teacher "
                     f"momentum {p['momentum_teacher']:g}{_colour(p)}; {len(pre['epochs'])} epochs of "
                     f"{p['epoch_size']} frames on `{p['frames']}`"
                     + (f" ({pre['seconds'] / 60:.0f} minutes)" if pre.get("seconds") else "")
                     + f"; loss {pre['epochs'][0]['loss']:.2f} after the first epoch, {last['loss']:.2f} after "
                     f"the last (DINO's term alone scores ln {p['out_dim']} = {math.log(p['out_dim']):.2f} for a "
                     "uniform prediction).")
    extra = rec.get("eval_data")
    lines.append(f"Both backbones {st['blocks']} blocks; head phase only, the same budget ({st['epochs_head']} epochs "
                 f"of {st['epoch_size']} images at {st['resolution']}, seed {st['seed']}); k-NN: the train split's "
                 f"labelled patches vote for each test patch (k {st['k']}, temperature {st['temperature']:g}). "
                 f"mIoU / mAcc on the test split ({rec['random']['head']['patches']} patches)"
                 + (f" and on `{extra['data']}` ({extra['images']} more frames, every split, "
                    f"{rec['random']['eval_data']['head']['patches']} patches)" if extra else "") + ":")
    header = "| backbone | head, test split | k-NN, test split |"
    if extra:
        header += " head, more frames | k-NN, more frames |"
    lines += ["", header, "|---" * header.count(" | ") + "|---|"]
    ssl_label = method.split(" (")[0] + " on unlabelled frames"
    for name, label in (("random", "random (DINO's initialisation)"), ("ssl", ssl_label)):
        r = rec[name]
        parts = [r["head"], r["knn"]] + ([r["eval_data"]["head"], r["eval_data"]["knn"]] if extra else [])
        lines.append(f"| {label} | " + " | ".join(f"{x['miou']:.3f} / {x['macc']:.3f}" for x in parts) + " |")
    return "\n".join(lines + ["", origin({"ssl_vs_random.json": rec})])


def bf16_training(results: Path) -> str:
    """The same CPU-preset train.run in float32 and with bf16 matmul inputs (train.dtype_compare)."""
    rec = load(results, "bf16_training.json")
    st, ratio = rec["settings"], rec["bf16_over_f32"]
    lines = [f"The CPU preset (`train.dtype_compare`: {st['blocks']} blocks at {st['resolution']}, "
             f"{st['epochs_head']} head and {st['epochs_finetune']} finetune epochs of {st['epoch_size']} images, "
             f"init {st['init']}, seed {st['seed']}) trained twice, in float32 and with bf16 matmul inputs (float32 "
             f"master weights), on a {describe(rec['machine'])}. Per epoch, train loss and validation mIoU; then the "
             "test scores at the best validation epoch and the median step times:", "",
             "| epoch | float32 train loss | bf16 train loss | float32 val mIoU | bf16 val mIoU |", "|---|---|---|---|---|"]
    for a, b in zip(rec["float32"]["curve"], rec["bfloat16"]["curve"]):
        lines.append(f"| {a['phase']} {a['epoch']} | {a['train_loss']:.4f} | {b['train_loss']:.4f} | "
                     f"{a['val_miou']:.3f} | {b['val_miou']:.3f} |")
    f32, bf16 = rec["float32"], rec["bfloat16"]
    steps = "; ".join(f"{phase} step {f32['training'][phase + '_step_s'] * 1e3:.0f} ms float32, "
                      f"{bf16['training'][phase + '_step_s'] * 1e3:.0f} ms bf16 (bf16 takes "
                      f"{ratio[phase + '_step_time']:.2f}x as long)"
                      for phase in ("head", "finetune") if phase + "_step_time" in ratio)
    lines += ["", f"Test mIoU / mAcc (each run's best validation epoch: {f32['test']['epoch']} for float32, "
              f"{bf16['test']['epoch']} for bf16): float32 {f32['test']['miou']:.3f} / {f32['test']['macc']:.3f}, bf16 "
              f"{bf16['test']['miou']:.3f} / {bf16['test']['macc']:.3f}. {steps}. "
              + origin({"bf16_training.json": rec})]
    return "\n".join(lines)


BLOCKS = {"parity": parity, "closed-loop": closed_loop, "closed-loop-layouts": closed_loop_layouts, "sim-preset": sim_preset,
          "sim-hard-preset": sim_hard_preset, "heldout-perception": heldout_perception, "bench": bench, "bench-notes": bench_notes,
          "train-steps": train_steps, "ssl": ssl, "bf16-training": bf16_training, "profile": profile, "profile-cnn": profile_cnn,
          "multiprocess": multiprocess, "pretrain-recipe": pretrain_recipe, "runtimes": runtimes}


def wrap(block: str) -> str:
    """Prose lines longer than WIDTH wrapped as the README's hand-written prose is (never inside a number range)."""
    return "\n".join(line if line.startswith("|") or len(line) <= WIDTH else
                     textwrap.fill(line, WIDTH, break_long_words=False, break_on_hyphens=False)
                     for line in block.split("\n"))


def render(text: str, results: Path = RESULTS) -> str:
    """`text` with every results block regenerated; ResultsError for an unknown or a missing block."""
    found = [m.group("name") for m in MARKER.finditer(text)]
    unknown = [n for n in found if n not in BLOCKS]
    if unknown:
        raise ResultsError(f"README block <!-- results:{unknown[0]} --> has no renderer (known: {', '.join(BLOCKS)})")
    missing = [n for n in BLOCKS if n not in found]
    if missing:
        raise ResultsError(f"README lacks the block <!-- results:{missing[0]} --> ... <!-- /results:{missing[0]} -->")
    return MARKER.sub(lambda m: f"<!-- results:{m['name']} -->\n{wrap(_block(m['name'], results))}\n"
                                f"<!-- /results:{m['name']} -->", text)


def _block(name: str, results: Path) -> str:
    """One block's rendering; a results file of the wrong shape (a field missing or of another type) is a
    ResultsError naming the block and the file it was reading, not a traceback."""
    formats.READ.clear()
    try:
        return BLOCKS[name](results)
    except ResultsError:
        raise
    except (KeyError, TypeError, IndexError, AttributeError, ValueError) as e:
        where = formats.READ[-1] if formats.READ else results
        what = f"missing field {e}" if isinstance(e, KeyError) else f"{type(e).__name__}: {e}"
        raise ResultsError(f"block '{name}': {where} does not have the shape it needs ({what})") from None


def first_difference(text: str, results: Path = RESULTS) -> str | None:
    """The name of the first block whose README text differs from its rendering, or None."""
    rendered = {m["name"]: m["body"] for m in MARKER.finditer(render(text, results))}
    for m in MARKER.finditer(text):
        if m["body"] != rendered[m["name"]]:
            return m["name"]
    return None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m results.render", description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="compare only; exit 1 if the README differs")
    parser.add_argument("--readme", type=Path, default=README)
    parser.add_argument("--results", type=Path, default=RESULTS, help="folder of the results JSON files")
    args = parser.parse_args(argv)
    try:
        text = args.readme.read_text()
        if args.check:
            name = first_difference(text, args.results)
            if name:
                print(f"results.render: {args.readme.name}: block '{name}' differs from {args.results} "
                      "(run python -m results.render)", file=sys.stderr)
                return 1
            return 0
        new = render(text, args.results)
    except (ResultsError, KeyError, OSError) as e:
        print(f"results.render: error: {e if not isinstance(e, KeyError) else f'missing field {e}'}", file=sys.stderr)
        return 2
    if new != text:
        args.readme.write_text(new)
        print(f"wrote {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
