"""Run a converted backbone on one camera frame: print feature shapes and timing, save CLS attention maps.

    python -m nav.show_attention --backbone runs/backbone --frame nav/assets/duckietown_frame.jpg \
        --resolution 480 --out runs/attention.png

The frame is resized to R x R (cv2 INTER_LINEAR), scaled to [0, 1] and ImageNet-normalised, as the authors
did. The PNG tiles the input, the mean over heads and each head's CLS-token attention of the last block
(patch grid upsampled x8 by repetition), each head min-max scaled for display.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from nav.robot.frame_sources import read_frame
from vitjax import attention_maps, preprocess, store, vit
from cli.exit_codes import EXIT_REFUSED
from cli.output_path import check_image_writable, image_only
from vitjax.atomic_dir import atomic_file, check_output
from vitjax.resolution import check_resolution


def prepare(rgb: np.ndarray, resolution: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (1, R, R, 3) float32 normalised."""
    resized = cv2.resize(rgb, (resolution, resolution), interpolation=cv2.INTER_LINEAR)
    return preprocess.normalize_uint8(resized)[None]


def _tile(gray: np.ndarray, title: str) -> np.ndarray:
    """(R, R) float map -> (R, R, 3) uint8 BGR heat map with a title."""
    lo, hi = float(gray.min()), float(gray.max())
    scaled = ((gray - lo) / (hi - lo + 1e-12) * 255).astype(np.uint8)
    tile = cv2.applyColorMap(scaled, cv2.COLORMAP_INFERNO)
    cv2.putText(tile, title, (6, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def attention_sheet(rgb_resized: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """Input and (heads, R, R) maps -> one BGR image, 4 tiles a row."""
    tiles = [cv2.cvtColor(rgb_resized, cv2.COLOR_RGB2BGR), _tile(maps.mean(0), "mean")]
    tiles += [_tile(m, f"head {i}") for i, m in enumerate(maps)]
    while len(tiles) % 4:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i : i + 4], axis=1) for i in range(0, len(tiles), 4)]
    return np.concatenate(rows, axis=0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nav.show_attention", description=__doc__.split("\n")[0])
    parser.add_argument("--backbone", required=True, type=Path, help="directory from convert.dino_to_flax")
    parser.add_argument("--frame", required=True, type=Path, help="an RGB image file")
    parser.add_argument("--resolution", type=int, default=480, help="square input size, a multiple of 8")
    parser.add_argument("--out", type=Path, default=Path("runs/attention.png"))
    args = parser.parse_args(argv)
    try:
        check_resolution(args.resolution, "--resolution")
        check_image_writable(args.out, "--out")  # before anything loads or runs
        check_output(args.out, overwrite=True, owner=image_only, inputs=_inputs(args), flag="--out")
        params, config = vit.load(args.backbone)
        rgb = read_frame(args.frame)
    except (ValueError, OSError, store.CheckpointFormatError) as e:
        print(f"show_attention: error: {e}", file=sys.stderr)
        return EXIT_REFUSED

    r = args.resolution
    images = jnp.asarray(prepare(rgb, r))
    forward = jax.jit(lambda p, x: vit.apply_with_attention(p, x, config, rows="cls"))
    t0 = time.perf_counter()
    tokens, attn = jax.block_until_ready(forward(params, images))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    tokens, attn = jax.block_until_ready(forward(params, images))
    run_s = time.perf_counter() - t0
    grid = (r // config.patch_size, r // config.patch_size)
    features = tokens[:, 1:].reshape(1, *grid, config.dim)
    maps = np.asarray(attention_maps.cls_attention_maps(attn, grid, config.patch_size))[0]  # (heads, R, R)

    print(f"backbone: ViT-S/8, {config.depth} blocks, {vit.param_count(params):,} parameters ({args.backbone})")
    print(f"frame {rgb.shape[1]}x{rgb.shape[0]} -> input {tuple(images.shape)}")
    print(f"tokens {tuple(tokens.shape)}, patch features {tuple(features.shape)}, CLS attention {tuple(attn.shape)}")
    print(f"first call (compile + run) {compile_s:.2f} s, then {run_s * 1e3:.1f} ms per frame on {jax.devices()[0]}")
    resized = cv2.resize(rgb, (r, r), interpolation=cv2.INTER_LINEAR)
    ok, encoded = cv2.imencode(args.out.suffix, attention_sheet(resized, maps))
    try:  # whole or not at all; an existing --out is replaced only when it is an image (an earlier sheet)
        if not ok:
            raise OSError(f"cannot encode the sheet as {args.out.suffix}")
        with atomic_file(args.out, overwrite=True, owner=image_only, inputs=_inputs(args), flag="--out") as tmp:
            tmp.write_bytes(encoded.tobytes())
    except (ValueError, OSError) as e:  # OSError: --out's folder cannot be made, or the disk is full
        print(f"show_attention: error: cannot write {args.out}: {e}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}")
    return 0


def _inputs(args) -> list[tuple[str, Path]]:
    """What --out must never replace."""
    return [("--frame", args.frame), ("--backbone", args.backbone)]


if __name__ == "__main__":
    sys.exit(main())
