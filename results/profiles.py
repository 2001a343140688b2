"""The README's profile blocks: where the time of one frame goes (results/render.py renders them).

    profile      results/profile_step.json (+ results/profile_step_ffi.json): nav.bench.profile_step, the ViT step
    profile-cnn  results/profile_cnn.json: nav.bench.profile_cnn, each convolution of the CNN cuts beside PyTorch's
"""

from __future__ import annotations

from pathlib import Path

from results.formats import describe, load, origin

PROFILE_PARTS = (("patch_embed", "patch embedding"), ("dense", "qkv, proj, fc1, fc2"), ("head", "head"),
                 ("attention_mm", "attention matmuls"), ("softmax", "softmax"), ("layernorm", "LayerNorm"),
                 ("gelu", "GELU"), ("rest", "rest"))


# the JAX attention; the kernel's; the bf16 pipeline with the kernel (the last two optional)
PROFILE_FILES = ("profile_step.json", "profile_step_ffi.json", "profile_step_bf16_ffi.json")


def profile(results: Path) -> str:
    """Where one nav.step's time goes (nav.bench.profile_step): each part's share, the matmuls' share and rate;
    with profile_step_ffi.json (profile_step_bf16_ffi.json) also the rows of the fused attention kernel (with bf16
    matmuls), and every row's attention rate beside the dense matmuls'."""
    files, rows = {}, []
    for name in PROFILE_FILES:
        if name == PROFILE_FILES[0] or (results / name).exists():
            files[name] = load(results, name)
            rows += list(files[name]["rows"])  # a bad file fails while it is the one being read
    rec = files[PROFILE_FILES[0]]
    dtypes = sorted({r["compute_dtype"] for r in rows})
    lines = [f"One `nav.step` ({', '.join(dtypes)}, attention blocks of {rows[0]['attention_chunk']} queries) timed "
             f"whole and in parts (`nav.bench.profile_step`, {rec['rounds']} rounds of {rec['reps']} calls of every part and "
             f"of the whole; medians) on a "
             f"{describe(rec['machine'])}; each part's share of the whole step (the kernel's rows: its one call does "
             "the attention matmuls and the softmax, all under attention matmuls):", "",
             "| model | input | matmul inputs | attention | step ms | " + " | ".join(name for _, name in PROFILE_PARTS)
             + " | all matmuls | matmul GFLOP/s | attention GFLOP/s | dense GFLOP/s | 2048x2048 matmul GFLOP/s | "
               "parts / step |",
             "|---|---|---|---|---|" + "---|" * (len(PROFILE_PARTS) + 6)]
    order = lambda r: (r["depth"], r["resolution"], r["compute_dtype"], r.get("attention", {}).get("impl", "jax"))  # noqa: E731
    for r in sorted(rows, key=order):
        label = f"ViT {r['depth']} block" + ("s" if r["depth"] > 1 else "")
        att = r.get("attention", {})
        impl = {"jax": "JAX", "ffi": "kernel"}[att.get("impl", "jax")]
        rate_of = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731  (records before the attention rate)
        lines.append(f"| {label} | {r['resolution']} | {r['compute_dtype']} | {impl} | {r['step_s'] * 1e3:.1f} | "
                     + " | ".join(f"{r['shares'][key]:.0%}" for key, _ in PROFILE_PARTS)
                     + f" | {r['matmul_share']:.0%} | {r['matmul_gflops']:.0f} | {rate_of(att.get('gflops'))} | "
                     f"{rate_of(r.get('dense_gflops'))} | {r['square_matmul_gflops']:.0f} | "
                     f"{r['parts_sum_s'] / r['step_s']:.0%} |")
    return "\n".join(lines + ["", origin(files)])


CNN_IMPLS = (("vitjax", "vitjax"), ("xla_conv", "XLA convolution"), ("torch", "PyTorch"))


def profile_cnn(results: Path) -> str:
    """The CNN cuts' convolutions by kind (nav.bench.profile_cnn): ms per frame and GFLOP/s as vitjax runs them, as
    XLA's convolution would and as PyTorch does, then each backbone whole in both frameworks."""
    rec = load(results, "profile_cnn.json")
    rows = rec["rows"]
    lines = [f"Each convolution of the CNN cuts timed alone (`nav.bench.profile_cnn`, {rec['rounds']} rounds of "
             f"{rec['reps']} calls of every piece; medians) on a {describe(rec['machine'])}, summed over the times one "
             "frame runs it; then each backbone whole. A piece timed alone pays its framework's per-call dispatch "
             "(the compiled backbone does not), so the whole is the number to compare; \"rest\" is the backbone "
             "minus its convolutions (BatchNorm, ReLU, pooling, residual adds; XLA fuses most of them into the "
             "convolutions' outputs).", "",
             "| cut | input | kind | per frame | GFLOP | " + " | ".join(f"{n} ms" for _, n in CNN_IMPLS) + " | "
             + " | ".join(f"{n} GFLOP/s" for _, n in CNN_IMPLS) + " |", "|" + "---|" * 11]
    for r in rows:
        for name, g in r["kinds"].items():
            lines.append(f"| {r['arch']} | {r['resolution']} | {name} | {g['count']} | {g['gflop']:.2f} | "
                         + " | ".join(f"{g[k + '_ms']:.1f}" for k, _ in CNN_IMPLS) + " | "
                         + " | ".join(f"{g[k + '_gflops']:.0f}" for k, _ in CNN_IMPLS) + " |")
    lines += ["", "| cut | input | vitjax backbone ms (rest) | PyTorch backbone ms (rest) | PyTorch / vitjax |",
              "|---|---|---|---|---|"]
    for r in rows:
        b, rest = r["backbone_ms"], r["rest_ms"]
        lines.append(f"| {r['arch']} | {r['resolution']} | {b['vitjax']:.1f} ({rest['vitjax']:.1f}) | "
                     f"{b['torch']:.1f} ({rest['torch']:.1f}) | {r['backbone_ratio']:.2f} |")
    return "\n".join(lines + ["", origin({"profile_cnn.json": rec})])
