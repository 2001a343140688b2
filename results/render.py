"""Render the README's tables (and the sentences that quote their numbers) from the JSON files in results/.

    python -m results.render            # rewrite README.md between its <!-- results:NAME --> markers
    python -m results.render --check    # exit 1, one line naming the first block that differs

Only what lies between `<!-- results:NAME -->` and `<!-- /results:NAME -->` is generated; everything else in
the README is left as written. Blocks and their sources:

    parity       results/parity.json         python -m convert.parity_report --json results/parity.json
    closed-loop  results/closed_loop/*.json  python -m nav.evaluate ... --json results/closed_loop/NAME.json
    bench        results/bench.json, results/bench_960.json   python -m nav.bench ... --json results/bench.json
    bench-notes  the same, results/bf16_agreement.json        python -m train.evaluate ... --compute-dtype bfloat16
    train-steps  results/train_steps.json    python -m train.bench_steps ... --json results/train_steps.json
    sim-preset   results/sim_preset.json     python -m train.evaluate --run runs/sim --data data/sim_3000 ... --json

results/paper.json holds the paper's own numbers that the tables print beside ours. Standard library only: the
renderer reads JSON and writes text, so it runs (and the README test passes) without jax or torch.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import textwrap
from pathlib import Path

RESULTS = Path(__file__).resolve().parent
README = RESULTS.parent / "README.md"
MARKER = re.compile(r"<!-- results:(?P<name>[a-z0-9-]+) -->\n(?P<body>.*?)<!-- /results:(?P=name) -->", re.S)

ISA_NAMES = {"avx512_bf16": "AVX512-BF16", "amx_bf16": "AMX"}  # what decides the bf16 speed-up
WIDTH = 115  # the README's prose line length; table rows are never wrapped


class ResultsError(ValueError):
    """A results file is missing or lacks what a table needs; the message names the file."""


def load(results: Path, name: str) -> dict:
    path = results / name
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ResultsError(f"{path} is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ResultsError(f"{path} is not valid JSON: {e}") from None


# ---- number formats (one place, so a table keeps its look when its numbers change) ----

def sci(x: float, digits: int = 1) -> str:
    """3.3e-6 style: no exponent padding, no plus sign."""
    mantissa, exponent = f"{x:.{digits}e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def rate(x: float) -> str:
    """Images per second: three significant figures, at most two decimals (27.8, 4.21, 0.06)."""
    return f"{x:.0f}" if x >= 100 else f"{x:.1f}" if x >= 10 else f"{x:.2f}"


def span(lo: float, hi: float, fmt: str) -> str:
    a, b = format(lo, fmt), format(hi, fmt)
    return a if a == b else f"{a}-{b}"


def paper_number(x) -> str:
    return x if isinstance(x, str) else f"{x:g}"


def describe(machine: dict) -> str:
    """'2-vCPU Intel Xeon (AVX512-BF16, AMX), 24 GB, no GPU[, note]' from a run record's machine."""
    cpu = re.sub(r"\((R|TM)\)", "", machine.get("cpu_model") or "unknown CPU")
    cpu = re.sub(r"\s+(Processor|CPU)$", "", " ".join(cpu.split()))
    isa = [ISA_NAMES[f] for f in ISA_NAMES if f in (machine.get("isa") or [])]
    parts = [f"{machine.get('cpus')}-vCPU {cpu}" + (f" ({', '.join(isa)})" if isa else "")]
    if machine.get("ram_gb") is not None:
        parts.append(f"{machine['ram_gb']:.0f} GB")
    parts.append(", ".join(machine.get("gpus") or []) or "no GPU")
    if machine.get("note"):
        parts.append(machine["note"])
    return ", ".join(parts)


def origin(records: dict[str, dict]) -> str:
    """'From `results/a.json` and `results/b.json` (commit 128b752; transcribed ...).' for {file: record}."""
    groups: dict[str, list[str]] = {}
    for name, rec in records.items():
        commit = (rec.get("commit") or "unknown commit")[:7]
        how = ("transcribed from the README of that commit, raw output not kept" if rec.get("provenance")
               else f"{rec.get('date', '')[:10]}" + (", uncommitted changes" if rec.get("dirty") else ""))
        groups.setdefault(f"commit {commit}; {how}", []).append(f"`results/{name}`")
    clauses = []
    for what, files in groups.items():
        folders = {f.rsplit("/", 1)[0] for f in files}
        if len(files) > 2 and len(folders) == 1:  # a folder of runs: name the folder, not every file
            files = [f"{folders.pop()}/`"]
        clauses.append(f"{' and '.join(files)} ({what})")
    return f"From {'; '.join(clauses)}."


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
DRIVER_ORDER = ("privileged", "vit-", "dt-core", "dt-core-agent", "hsv")
BASELINE_NAMES = {"dt-core": "dt-core lane follower", "dt-core-agent": "dt-core lane follower, agent.yaml"}


def _driver(name: str, rec: dict) -> tuple[tuple, str]:
    """(sort key, the driver's name in the table) of one closed-loop record; a ResultsError names a file that
    lacks what the table needs."""
    try:
        model, res = rec["model"], rec["resolution"]
        for r in rec["runs"]:
            _ = r["direction"], r["minor"], r["major"], r["target"]
        _ = rec["scene"], rec["map"], rec["max_seconds"]
    except (KeyError, TypeError) as e:
        raise ResultsError(f"results/{name} lacks {e} (write it with python -m nav.evaluate --json)") from None
    if model.startswith("privileged"):
        offset = rec.get("offset_m") or 0.0
        return (0, offset != 0, -offset), "privileged (true pose)" + (f", {offset * 100:+.0f} cm" if offset else "")
    if model.startswith("vit-"):
        dtype = rec.get("compute_dtype") or "float32"
        label = f"ViT-{model[4:]} {'bf16' if dtype == 'bfloat16' else 'f32'}, `{rec.get('source', '?')}`"
        return (1, int(model[4:]), res or 0, dtype, rec.get("source") or ""), label
    rank = next((i for i, prefix in enumerate(DRIVER_ORDER) if model == prefix or model.startswith(prefix + " ")),
                len(DRIVER_ORDER))
    return (rank, model), BASELINE_NAMES.get(model, model.replace("hsv", "HSV lines + our controller"))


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
            f"{title} (`--scene {scene}`), minor / major, laps driven in parentheses:", "",
            f"| driver | input | camera | map | outer | inner | total | policy ms / hold | {paper_head} |",
            "|---|---|---|---|---|---|---|---|---|"]
        order = lambda r: (r[0], MAP_ORDER.index(r[1]) if r[1] in MAP_ORDER else len(MAP_ORDER), r[1])
        for key, map_name, label, rec in sorted(rows[scene], key=order):
            runs = {r["direction"]: r for r in rec["runs"]}
            ms = [r["policy_s"] * 1e3 for r in rec["runs"] if r.get("policy_s") is not None]
            hold = [r["hold_frames"] for r in rec["runs"] if r.get("hold_frames") is not None]
            timing = f"{span(min(ms), max(ms), '.0f')} / {span(min(hold), max(hold), '.0f')}" if ms and hold else "-"
            cells = [f"{_loop_cell(runs[d], rec['max_seconds'])} ({runs[d]['target']})" if d in runs else "-"
                     for d in ("outer", "inner")]
            total = f"{sum(r['minor'] for r in rec['runs'])} / {sum(r['major'] for r in rec['runs'])}"
            res = "-" if rec["resolution"] is None else rec["resolution"]
            camera = "x".join(map(str, rec.get("sim_resolution") or ())) or "-"
            lines.append(f"| {label} | {res} | {camera} | {map_name} | {cells[0]} | {cells[1]} | {total} | {timing} | "
                         f"{theirs(paper, rec['model'], rec['resolution'])} |")
    return "\n".join(lines + ["", origin(records)])


def _bench_rows(results: Path):
    files = {name: load(results, name) for name in ("bench.json", "bench_960.json")}
    rows = sorted((row for rec in files.values() for row in rec["rows"]), key=lambda r: (r["depth"], r["resolution"]))
    return files, rows


def bench(results: Path) -> str:
    files, rows = _bench_rows(results)
    paper = {(p["depth"], p["resolution"]): p for p in load(results, "paper.json")["table_i"]}
    main = files["bench.json"]
    machines = {describe(rec["machine"]) for rec in files.values()}
    lines = [f"Measured on a {' / '.join(sorted(machines))} (ranges below are the min-max of the paired ratios over "
             f"{main['reps']} rounds). " + origin(files), "",
             "| model | input | output | patches | params (ViT+head) | vitjax f32 im/s | vitjax bf16 im/s | PyTorch im/s "
             "| ratio f32 | ratio bf16 | peak RSS vitjax / PyTorch | f32 share of matmul | paper CPU / GPU (i7 16 "
             "threads / RTX 3060) |", "|" + "---|" * 13]
    for row in rows:
        j, b, t = row["vitjax"], row.get("vitjax-bf16", {}), row.get("torch", {})

        def ratio(fw):
            if "ratio" not in fw:
                return "-"
            lo, hi = fw.get("ratio_range") or (min(fw["paired_ratios"]), max(fw["paired_ratios"]))
            return f"{fw['ratio']:.2f} ({lo:.2f}-{hi:.2f})"

        if "images_per_s" in t:
            torch_ips, rss = rate(t["images_per_s"]), f"{j['peak_rss_mb']:,.0f} / {t['peak_rss_mb']:,.0f} MB"
        else:
            torch_ips = f"not run (~{t['estimated_peak_gb']} GB)" if "estimated_peak_gb" in t else "not run"
            rss = f"{j['peak_rss_mb']:,.0f} MB / -"
        p = paper.get((row["depth"], row["resolution"]))
        theirs = f"{paper_number(p['cpu_images_per_s'])} / {paper_number(p['gpu_images_per_s'])}" if p else "-"
        lines.append(" | ".join([
            f"| {row['model']}", str(row["resolution"]), f"{row['output']}x{row['output']}", f"{row['patches']:,}",
            f"{j['params']:,}", rate(j["images_per_s"]), rate(b["images_per_s"]) if b else "-", torch_ips,
            ratio(j), ratio(b), rss, f"{j['share_of_matmul']:.0%}", theirs]) + " |")
    return "\n".join(lines + _peer_table(rows))


# nav.bench --peers: the runtimes a deployer would pick instead, by precision (OpenVINO's default is bf16 on AMX).
PEER_COLUMNS = (("torch-compile", "torch.compile"), ("onnxruntime", "ONNX Runtime"), ("openvino-f32", "OpenVINO f32"),
                ("openvino", "OpenVINO default"))
F32_PEERS = ("torch", "torch-compile", "onnxruntime", "openvino-f32")


def _peer_table(rows) -> list[str]:
    """Table I beside the deployment peers (rows measured with --peers): images/s of every pipeline, vitjax f32
    against the fastest f32 peer and vitjax bf16 against OpenVINO's default precision (paired ratios, min-max)."""
    rows = [r for r in rows if all("images_per_s" in r.get(p, {}) for p, _ in PEER_COLUMNS)]
    if not rows:
        return []
    precision = sorted({r["openvino"].get("openvino_precision", "?") for r in rows})
    versions = rows[0]
    lines = ["", "The same rows beside the runtimes a deployer would pick instead (`nav.bench --peers`): torch "
             f"{versions['torch-compile']['torch']} `torch.compile`, ONNX Runtime {versions['onnxruntime']['onnxruntime']} "
             f"and OpenVINO {versions['openvino']['openvino'].split('-')[0]} (its default precision here: "
             f"{', '.join(precision)}) on an ONNX export of the reference model, inside the same per-frame pipeline. "
             "Ratios > 1: vitjax faster, paired by round (min-max; the peers in rounds of their own beside vitjax).", "",
             "| model | input | vitjax f32 | vitjax bf16 | PyTorch eager | " + " | ".join(n for _, n in PEER_COLUMNS)
             + " | f32 vs fastest f32 peer | bf16 vs OpenVINO default | bf16 share of bf16 matmul |", "|" + "---|" * 12]
    for row in rows:
        j, b = row["vitjax"], row.get("vitjax-bf16", {})
        best = min(F32_PEERS, key=lambda p: row[p]["median_s"])

        def vs(fw, other):
            r = fw.get("ratios", {}).get(other)
            return f"{r['median']:.2f} ({r['range'][0]:.2f}-{r['range'][1]:.2f})" if r else "-"

        share = f"{b['share_of_bf16_matmul']:.0%}" if "share_of_bf16_matmul" in b else "-"
        lines.append(" | ".join([
            f"| {row['model']}", str(row["resolution"]), rate(j["images_per_s"]),
            rate(b["images_per_s"]) if b else "-", rate(row["torch"]["images_per_s"]),
            *(rate(row[p]["images_per_s"]) for p, _ in PEER_COLUMNS),
            f"{vs(j, best)} ({dict(PEER_COLUMNS).get(best, 'PyTorch eager')})", vs(b, "openvino"), share]) + " |")
    return lines


def bench_notes(results: Path) -> str:
    """The sentences under Table I that quote its numbers (and the bf16 agreement)."""
    files, rows = _bench_rows(results)
    out = []
    big = [r for r in rows if r["depth"] == max(x["depth"] for x in rows) and r["resolution"] == max(
        x["resolution"] for x in rows)]
    if big:
        r = big[0]
        dense = r.get("torch", {}).get("estimated_peak_gb")
        out.append(f"ViT-{r['depth']} at {r['resolution']}x{r['resolution']} peaks at {r['vitjax']['peak_rss_mb']:,.0f} "
                   "MB thanks to the query-chunked attention" + (f" (dense attention needs ~{dense} GB there)."
                                                                 if dense else "."))
    small = [r for r in rows if "matmul_gflops" in r["vitjax"] and "images_per_s" in r.get("torch", {})]
    if small:
        r = min(small, key=lambda x: (x["resolution"], x["depth"]))
        ceiling = r["vitjax"]["matmul_gflops"] / r["gflop_per_frame"]
        torch_ips = r["torch"]["images_per_s"]
        out.append(f"At {r['resolution']} the f32 pipeline is matmul-bound: ViT-{r['depth']} + head is "
                   f"{r['gflop_per_frame']:.2f} GFLOP, so even at the full 2048x2048 matmul rate "
                   f"({r['vitjax']['matmul_gflops']:.0f} GFLOP/s in these rounds) it would reach {ceiling:.0f} im/s, "
                   f"{ceiling / torch_ips:.1f}x PyTorch's {rate(torch_ips)}: a larger float32 speed-up at "
                   f"{r['resolution']} would need LayerNorm, softmax, GELU and {r['patches']}-row matmuls to run as "
                   "fast as one large square matmul.")
    paired = [r for r in rows if "images_per_s" in r.get("vitjax-bf16", {}) and "ratio" in r["vitjax-bf16"]]
    if paired:
        speed = [r["vitjax-bf16"]["images_per_s"] / r["vitjax"]["images_per_s"] for r in paired]
        vs_torch = [r["vitjax-bf16"]["ratio"] for r in paired]
        at = " and ".join(map(str, sorted({r["resolution"] for r in paired})))
        agree = load(results, "bf16_agreement.json")
        shares = sorted((int(res), s["bfloat16"]["agreement_with_float32"]) for res, s in agree["results"].items())
        (res0, share0), others = shares[0], [f"{100 * a:.2f}% at {res}" for res, a in shares[1:]]
        out.append("bf16 (`--compute-dtype bfloat16`, bf16 matmul inputs with f32 accumulation) is "
                   f"{span(min(speed), max(speed), '.1f')}x faster than f32 and "
                   f"{span(min(vs_torch), max(vs_torch), '.1f')}x PyTorch at {at}, and predicts the same class as "
                   f"f32 on {100 * share0:.2f}% of the bundled {agree['split']} patches at {res0}"
                   + (f" ({', '.join(others)})" if others else "") + ". " + origin({"bf16_agreement.json": agree}))
    return "\n".join(out)


def train_steps(results: Path) -> str:
    rec = load(results, "train_steps.json")
    out = []
    for row in rec["rows"]:
        ph = row["phases"]
        parts = []
        for phase, name in (("head", "head phase"), ("finetune", "full finetune")):
            if phase not in ph:
                continue
            p = ph[phase]
            text = f"{name} {p['vitjax_patches_per_s']:,.0f}"
            if "torch_patches_per_s" in p:
                text += f" vs {p['torch_patches_per_s']:,.0f} patches/s ({p['ratio']:.2f}x"
            else:
                text += " patches/s ("
            if phase == "finetune":
                text += f"{'; ' if 'ratio' in p else ''}{row['patches'] / p['vitjax_patches_per_s']:.1f} s per step"
            parts.append(text + ")")
        out.append(f"Training steps at {row['resolution']}, {rec['blocks']} blocks, batch {rec['batch_size']} "
                   "(`train.bench_steps --torch`, same process and threads; PyTorch = reference ViT + head, Adam / "
                   f"AdamW): {', '.join(parts)}.")
    return " ".join(out) + " " + origin({"train_steps.json": rec})


def sim_preset(results: Path) -> str:
    """The closed-loop driver's recipe: training time and test scores of the --preset sim run."""
    rec = load(results, "sim_preset.json")
    try:
        t, names, rows = rec["training"], rec["class_names"], rec["results"]
        parts = []
        for res, row in sorted(rows.items(), key=lambda kv: int(kv[0])):
            ious = ", ".join(f"{n} {v:.2f}" for n, v in zip(names, row["iou_per_class"]) if v is not None)
            parts.append(f"at {res}: mIoU {row['miou']:.3f}, mAcc {row['macc']:.3f} (IoU {ious})")
        minutes = t["seconds"] / 60
    except (KeyError, TypeError, ValueError) as e:
        raise ResultsError(f"results/sim_preset.json lacks {e} (write it with python -m train.evaluate --json)") \
            from None
    return (f"`--preset sim` trained `{rec['run']}` on `{rec['data']}` in {minutes:.0f} minutes on a "
            f"{describe(rec['machine'])} ({t['epochs']} epochs; median step {t['head_step_s'] * 1e3:.0f} ms head, "
            f"{t['finetune_step_s'] * 1e3:.0f} ms finetune). On its {rec['split']} split, " + "; ".join(parts)
            + ". " + origin({"sim_preset.json": rec}))


BLOCKS = {"parity": parity, "closed-loop": closed_loop, "sim-preset": sim_preset, "bench": bench, "bench-notes": bench_notes,
          "train-steps": train_steps}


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
    return MARKER.sub(lambda m: f"<!-- results:{m['name']} -->\n{wrap(BLOCKS[m['name']](results))}\n"
                                f"<!-- /results:{m['name']} -->", text)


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
