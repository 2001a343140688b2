"""Numerical parity of the converted JAX ViT-S/8 with the PyTorch reference: the README's parity table.

    python -m convert.parity_report --json results/parity.json

A random DINO-shaped PyTorch model (convert.torch_reference.random_reference: non-trivial LayerNorm affines,
non-zero biases, peaked attention) is saved as a .pth and converted with convert.dino_to_flax at 1, 3 and 12
blocks; both models then run the same random image (float32, CPU) and the report gives the max abs difference
of the tokens after the final norm and of the last block's attention, per depth and input size, plus the
position-embedding resize (vitjax.pos_embed) against torch's own bicubic F.interpolate. tests/test_vit.py and
tests/test_pos_embed.py assert the same measurements against BOUNDS. Exit code 1 when a difference exceeds its
bound. The JSON starts with the run record (command, commit, machine, date: cli/run_record.py).
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import torch

from convert import dino_conversion
from convert.torch_reference import random_reference
from vitjax import pos_embed, vit
from cli import results_json
from cli.exit_codes import EXIT_REFUSED

SIZES = ((224, 224), (240, 240), (480, 480), (240, 320))
DEPTHS = (1, 3, 12)
POS_GRIDS = ((30, 30), (60, 60), (120, 120))
# Max abs difference allowed against torch float32: tokens (values of order 1 after the final norm), attention
# probabilities, and the resized position embedding.
BOUNDS = {"tokens": 1e-4, "attention": 1e-5, "pos_embed": 3e-5}


def parity_images(h: int, w: int) -> np.ndarray:
    """The fixed random input of one size, NCHW float32 (the seed depends on the size only)."""
    return np.random.default_rng(h * 1000 + w).standard_normal((1, 3, h, w)).astype(np.float32)


def converted_models(reference, workdir, depths=DEPTHS) -> dict:
    """{depth: (params, config)} of `reference` through the real converter (a .pth on disk, dino_conversion,
    vit.load), as a user converts DINO's file."""
    workdir = Path(workdir)
    pth = workdir / "dino_deitsmall8_random.pth"
    torch.save(reference.state_dict(), pth)
    out = {}
    for depth in depths:
        target = workdir / f"backbone_{depth}"
        dino_conversion.convert(pth, target, blocks=depth)
        out[depth] = vit.load(target)
    return out


@functools.partial(jax.jit, static_argnums=(2,))
def _apply_with_attention(params, images, config):
    return vit.apply_with_attention(params, images, config)


def max_abs_diff(reference, params, config, images: np.ndarray) -> tuple[float, float]:
    """(tokens, last attention) max abs difference between `reference` cut to config.depth blocks and the JAX
    model on NCHW `images`; ValueError when the output shapes differ."""
    with torch.no_grad():
        ref_tokens, ref_attn = reference(torch.from_numpy(images), n_blocks=config.depth)
    tokens, attn = _apply_with_attention(params, jnp.asarray(images.transpose(0, 2, 3, 1)), config)
    if tokens.shape != tuple(ref_tokens.shape) or attn.shape != tuple(ref_attn.shape):
        raise ValueError(f"shapes differ: tokens {tokens.shape} vs {tuple(ref_tokens.shape)}, "
                         f"attention {attn.shape} vs {tuple(ref_attn.shape)}")
    return (float(np.abs(np.asarray(tokens) - ref_tokens.numpy()).max()),
            float(np.abs(np.asarray(attn) - ref_attn.numpy()).max()))


def torch_resize(values: np.ndarray, grid, dtype) -> np.ndarray:
    """values (28, 28, D) -> torch's bicubic with DINO's scale factors, as float64 numpy (gh, gw, D)."""
    x = torch.from_numpy(values).to(dtype).permute(2, 0, 1)[None]
    sf = pos_embed.dino_scale_factors(grid, values.shape[0])
    return torch.nn.functional.interpolate(x, scale_factor=sf, mode="bicubic")[0].permute(1, 2, 0).double().numpy()


def pos_embed_values() -> np.ndarray:
    """The fixed random (28, 28, 64) float32 grid the resize is compared on."""
    return np.random.default_rng(0).standard_normal((28, 28, 64)).astype(np.float32)


def pos_embed_diff(grid, dtype=torch.float32) -> float:
    """Max abs difference of vitjax's resize of pos_embed_values() to `grid` from torch's in `dtype`."""
    values = pos_embed_values()
    ours = np.asarray(jax.jit(pos_embed.interpolate_grid, static_argnums=1)(jnp.asarray(values), tuple(grid)))
    ref = torch_resize(values if dtype == torch.float32 else values.astype(np.float64), grid, dtype)
    return float(np.abs(ours - ref).max())


def measure(depths=None, sizes=None, grids=None) -> dict:
    """The report's data: {"bounds", "dtype", "device", "reference", "torch", "vit": [{"depth", "size", "tokens",
    "attention"}], "pos_embed": [{"grid", "vs_torch_float32"}]}; None = the module's DEPTHS / SIZES / POS_GRIDS."""
    depths, sizes, grids = depths or DEPTHS, sizes or SIZES, grids or POS_GRIDS
    torch.set_num_threads(os.cpu_count() or 1)
    reference = random_reference(depth=12, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        models = converted_models(reference, tmp, depths)
        rows = []
        for h, w in sizes:
            images = parity_images(h, w)
            for depth in depths:
                tok, att = max_abs_diff(reference, *models[depth], images)
                rows.append({"depth": depth, "size": [h, w], "tokens": tok, "attention": att})
    return {"bounds": BOUNDS, "dtype": "float32", "device": str(jax.devices()[0]),
            "reference": "convert.torch_reference.random_reference(depth=12, seed=0)", "torch": torch.__version__,
            "vit": rows, "pos_embed": [{"grid": list(g), "vs_torch_float32": pos_embed_diff(g)} for g in grids]}


def violations(report: dict) -> list[str]:
    """One line per measured difference above its bound."""
    b = report["bounds"]
    bad = [f"depth {r['depth']} {r['size'][0]}x{r['size'][1]} {k} {r[k]:.2e} > {b[k]:.0e}"
           for r in report["vit"] for k in ("tokens", "attention") if r[k] > b[k]]
    return bad + [f"pos_embed {g['grid'][0]}x{g['grid'][1]} {g['vs_torch_float32']:.2e} > {b['pos_embed']:.0e}"
                  for g in report["pos_embed"] if g["vs_torch_float32"] > b["pos_embed"]]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m convert.parity_report", description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path, default=None, help="write the report (with the run record) here")
    args = parser.parse_args(argv)
    if args.json:
        try:  # before the measurement; an existing file is replaced only when it is this command's report
            results_json.check_json(args.json, "convert.parity_report", ())
        except ValueError as e:
            print(f"parity_report: error: {e}", file=sys.stderr)
            return EXIT_REFUSED
    report = measure()
    for r in report["vit"]:
        print(f"depth {r['depth']:2d} {r['size'][0]}x{r['size'][1]}: tokens {r['tokens']:.2e}, "
              f"last attention {r['attention']:.2e}")
    for g in report["pos_embed"]:
        print(f"pos_embed {g['grid'][0]}x{g['grid'][1]}: {g['vs_torch_float32']:.2e} vs torch float32")
    if args.json:
        results_json.write_json(args.json, report, "convert.parity_report", argv)
        print(f"wrote {args.json}")
    bad = violations(report)
    for line in bad:
        print(f"parity_report: over the bound: {line}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
