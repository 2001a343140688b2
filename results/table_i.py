"""The README's Table I (the benchmark, with the test mIoU of the CPU-preset models) and the sentences under it.

    bench        results/table_i.json, results/table_i_960.json (all four backbones, one machine: nav.bench
                 --depths 1 3 --cnns cnn24 cnn32), results/quality/cpu_<model>.json (test mIoU / mAcc of each
                 CPU-preset backbone), and results/bench.json (the ViTs beside the deployment peers, --peers)
    bench-notes  the same, results/bf16_agreement.json
"""

from __future__ import annotations

from pathlib import Path

from results.formats import describe, load, origin, paper_number, rate, span


TABLE_FILES = ("table_i.json", "table_i_960.json")  # Table I: every backbone, one run per resolution group
PEER_FILE = "bench.json"  # the rows measured beside the deployment peers
# The CPU-preset model of each backbone (train.run --preset cpu), scored by train.evaluate on the bundled test split.
QUALITY_FILES = {1: "quality/cpu_vit1.json", 3: "quality/cpu_vit3.json", "cnn24": "quality/cpu_cnn24.json",
                 "cnn32": "quality/cpu_cnn32.json"}


def model_key(row: dict):
    """A Table I row's model: its ViT depth (int) or CNN arch (str), as nav.bench and paper.json write them."""
    return row["depth"] if "depth" in row else row["arch"]


def _order(row: dict) -> tuple:
    key = model_key(row)
    return (0, key, "") if isinstance(key, int) else (1, 0, key), row["resolution"]


def _bench_rows(results: Path, names=TABLE_FILES):
    files = {name: load(results, name) for name in names}
    rows = sorted((row for rec in files.values() for row in rec["rows"]), key=_order)
    return files, rows


def _quality(results: Path) -> dict:
    return {key: load(results, name) for key, name in QUALITY_FILES.items()}


def _quality_cell(quality: dict, row: dict) -> str:
    scores = quality.get(model_key(row), {}).get("results", {}).get(str(row["resolution"]))
    return f"{scores['miou']:.2f} / {scores['macc']:.2f}" if scores else "-"


def bench(results: Path) -> str:
    files, rows = _bench_rows(results)
    quality = _quality(results)
    paper = {(model_key(p), p["resolution"]): p for p in load(results, "paper.json")["table_i"]}
    main = files[TABLE_FILES[0]]
    machines = {describe(rec["machine"]) for rec in files.values()}
    trained = sorted({q["train_resolution"] for q in quality.values()})
    lines = [f"Measured on a {' / '.join(sorted(machines))} (ranges below are the min-max of the paired ratios over "
             f"{span(min(r['reps'] for r in files.values()), main['reps'], 'd')} rounds). " + origin(files)
             + " Test mIoU / mAcc: the CPU-preset model of each backbone (`--preset cpu`, random backbone, trained "
             f"at {', '.join(map(str, trained))}) on the bundled test split. " + origin(
                 {name: quality[key] for key, name in QUALITY_FILES.items()}), "",
             "| model | input | output | patches | params (backbone+head) | vitjax f32 im/s | vitjax bf16 im/s | "
             "vitjax f32 + attention kernel im/s | `auto` picks (im/s) | "
             "PyTorch im/s | ratio f32 | ratio bf16 | peak RSS vitjax / PyTorch | f32 share of matmul | test mIoU / "
             "mAcc (CPU preset) | paper CPU / GPU im/s, mIoU (i7 16 threads / RTX 3060, DINO weights) |",
             "|" + "---|" * 16]
    for row in rows:
        j, b, t = row["vitjax"], row.get("vitjax-bf16", {}), row.get("torch", {})
        ffi, auto = row.get("vitjax-ffi", {}), row.get("vitjax-auto", {})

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
        p = paper.get((model_key(row), row["resolution"]))
        theirs = (f"{paper_number(p['cpu_images_per_s'])} / {paper_number(p['gpu_images_per_s'])}, {p['miou']:.2f}"
                  if p else "-")
        lines.append(" | ".join([
            f"| {row['model']}", str(row["resolution"]), f"{row['output']}x{row['output']}", f"{row['patches']:,}",
            f"{j['params']:,}", rate(j["images_per_s"]), rate(b["images_per_s"]) if b else "-",
            rate(ffi["images_per_s"]) if "images_per_s" in ffi else "-",
            f"{auto['auto']['winner']} ({rate(auto['images_per_s'])})" if "images_per_s" in auto else "-", torch_ips,
            ratio(j), ratio(b), rss, f"{j['share_of_matmul']:.0%}", _quality_cell(quality, row), theirs]) + " |")
    peers, peer_rows = _bench_rows(results, (PEER_FILE,))
    return "\n".join(lines + peer_table(peer_rows, peers[PEER_FILE]))


# nav.bench --peers: the runtimes a deployer would pick instead, by precision (OpenVINO's default is bf16 on AMX).
PEER_COLUMNS = (("torch-compile", "torch.compile"), ("onnxruntime", "ONNX Runtime"), ("openvino-f32", "OpenVINO f32"),
                ("openvino", "OpenVINO default"))
F32_PEERS = ("torch", "torch-compile", "onnxruntime", "openvino-f32")


def peer_table(rows, record: dict | None = None) -> list[str]:
    """Table I beside the deployment peers (rows measured with --peers): images/s of every pipeline, vitjax f32
    (and f32 with the attention kernel, rows measured with --ffi) against the fastest f32 peer, vitjax bf16 and
    what `auto` picks (rows measured with --auto) against OpenVINO's default precision (paired ratios, min-max)."""
    rows = [r for r in rows if all("images_per_s" in r.get(p, {}) for p, _ in PEER_COLUMNS)]
    if not rows:
        return []
    precision = sorted({r["openvino"].get("openvino_precision", "?") for r in rows})
    versions = rows[0]
    where = (f"Measured on a {describe(record['machine'])}, over {record['reps']} rounds. {origin({PEER_FILE: record})} "
             if record else "")
    lines = ["", "The ViT rows beside the runtimes a deployer would pick instead (`nav.bench --peers`): torch "
             f"{versions['torch-compile']['torch']} `torch.compile`, ONNX Runtime {versions['onnxruntime']['onnxruntime']} "
             f"and OpenVINO {versions['openvino']['openvino'].split('-')[0]} (its default precision here: "
             f"{', '.join(precision)}) on an ONNX export of the reference model, inside the same per-frame pipeline. "
             "Ratios > 1: vitjax faster, paired by round (min-max; the peers in rounds of their own beside vitjax, "
             "whose images/s here are from those rounds; PyTorch eager's from Table I's). The fastest f32 peer is the "
             "one with the smallest paired ratio. "
             + where, "",
             "| model | input | vitjax f32 | vitjax f32 + attention kernel | vitjax bf16 | `auto` picks | PyTorch eager | "
             + " | ".join(n for _, n in PEER_COLUMNS) + " | f32 vs fastest f32 peer | f32 + kernel vs fastest f32 peer | "
             "bf16 vs OpenVINO default | `auto` vs OpenVINO default | bf16 share of bf16 matmul |", "|" + "---|" * 16]
    for row in rows:
        j, b, k, a = row["vitjax"], row.get("vitjax-bf16", {}), row.get("vitjax-ffi", {}), row.get("vitjax-auto", {})

        def ips(fw):  # a vitjax pipeline's rate in the rounds it shared with the peers
            return rate(fw.get("peer_rounds", fw)["images_per_s"]) if "images_per_s" in fw else "-"

        def vs(fw, other):
            r = fw.get("ratios", {}).get(other)
            return f"{r['median']:.2f} ({r['range'][0]:.2f}-{r['range'][1]:.2f})" if r else "-"

        def vs_fastest(fw):  # the f32 peer with the smallest paired ratio: the one that does best against fw
            paired = [p for p in F32_PEERS if p in fw.get("ratios", {})]
            if not paired:
                return "-"
            best = min(paired, key=lambda p: fw["ratios"][p]["median"])
            return f"{vs(fw, best)} ({dict(PEER_COLUMNS).get(best, 'PyTorch eager')})"

        share = f"{b['share_of_bf16_matmul']:.0%}" if "share_of_bf16_matmul" in b else "-"
        picked = f"{ips(a)} ({a['auto']['winner']})" if "auto" in a else "-"
        lines.append(" | ".join([
            f"| {row['model']}", str(row["resolution"]), ips(j), ips(k), ips(b), picked,
            rate(row["torch"]["images_per_s"]), *(rate(row[p]["images_per_s"]) for p, _ in PEER_COLUMNS),
            vs_fastest(j), vs_fastest(k), vs(b, "openvino"), vs(a, "openvino"), share]) + " |")
    return lines


def bench_notes(results: Path) -> str:
    """The sentences under Table I that quote its numbers (and the bf16 agreement)."""
    files, rows = _bench_rows(results)
    rows = [r for r in rows if "depth" in r]  # the notes quote the ViT rows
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
        out.append("bf16 (`--compute-dtype bfloat16`, bf16 matmul inputs with f32 accumulation) runs at "
                   f"{span(min(speed), max(speed), '.2f')}x the speed of f32 and "
                   f"{span(min(vs_torch), max(vs_torch), '.2f')}x PyTorch's at {at} in Table I, and predicts the same class as "
                   f"f32 on {100 * share0:.2f}% of the bundled {agree['split']} patches at {res0}"
                   + (f" ({', '.join(others)})" if others else "") + ". " + origin({"bf16_agreement.json": agree}))
    return "\n".join(out)
