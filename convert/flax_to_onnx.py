"""Export a trained model as an ONNX file for ONNX Runtime or OpenVINO, checked against the model itself.

    python -m convert.flax_to_onnx --run runs/sim --resolution 240 --out runs/sim_240.onnx
    python -m nav.run --run runs/sim_240.onnx --runtime openvino --source sim:vitjax_loop --task lane --frames 300

The graph (convert/onnx_export.py) takes one normalised (1, 3, R, R) float32 image and gives the (R/8)^2 patch
labels and log-probabilities. Before the file is renamed into place, ONNX Runtime runs it on up to 8 frames of
--frames (default: the bundled test frames, resized to R as nav.step resizes) against `segmenter.log_probs`: the
log-probabilities must agree within 1e-4 and at least 99.9% of the patches must get the same class, or nothing
is written (exit 1). An existing --out is replaced only with --overwrite and only when this command wrote it.
Needs the torch and bench extras (`pip install -e '.[torch,bench]'`). Bad input: one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import numpy as np

from cli.exit_codes import EXIT_REFUSED

ROOT = Path(__file__).resolve().parents[1]
BUNDLED_FRAMES = ROOT / "data" / "duckietown_sim" / "test" / "JPEGImages"
MAX_FRAMES = 8
MAX_LOG_PROB_DIFF = 1e-4
MIN_SAME_CLASS = 0.999
NEEDS = ("torch", "onnx", "onnxruntime")


class ExportMismatch(Exception):
    pass


def check_frames(folder: Path, resolution: int) -> np.ndarray:
    """(K, R, R, 3) uint8 RGB: up to MAX_FRAMES images of `folder` in name order, resized as nav.step does;
    ValueError naming the folder when it has none."""
    import cv2

    from vitjax import image_resize

    if not folder.is_dir():
        raise ValueError(f"--frames {folder} is not a directory")
    images = []
    for path in sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png")):
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is not None:
            images.append(np.asarray(image_resize.resize_linear(bgr[..., ::-1].copy(), (resolution, resolution))))
        if len(images) == MAX_FRAMES:
            break
    if not images:
        raise ValueError(f"--frames {folder} holds no readable .jpg or .png image")
    return np.stack(images)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m convert.flax_to_onnx", description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, type=Path, help="training run directory (or its model/)")
    parser.add_argument("--resolution", type=int, default=None, help="the graph's input R (default: training R)")
    parser.add_argument("--out", required=True, type=Path, help="the .onnx file to write")
    parser.add_argument("--frames", type=Path, default=BUNDLED_FRAMES, help="images for the parity check")
    parser.add_argument("--overwrite", action="store_true", help="replace an --out this command wrote")
    args = parser.parse_args(argv)
    missing = next((m for m in NEEDS if importlib.util.find_spec(m) is None), None)
    if missing:
        print(f"flax_to_onnx: error: the export needs {missing}: pip install -e '.[torch,bench]'", file=sys.stderr)
        return EXIT_REFUSED

    import vitjax
    from convert import onnx_export
    from vitjax import backbones
    from vitjax.atomic_dir import OutputRefused, check_output
    from vitjax.resolution import check_resolution
    from vitjax.store import CheckpointFormatError

    inputs = [("--run", args.run), ("--frames", args.frames)]
    try:
        check_output(args.out, overwrite=args.overwrite, owner=onnx_export.owner, inputs=inputs, flag="--out")
        model = vitjax.load(args.run)
        r = model.resolution if args.resolution is None else args.resolution
        check_resolution(r, patch=backbones.granularity(model.config.backbone))
        images = check_frames(args.frames, r)
    except (CheckpointFormatError, OutputRefused, ValueError, OSError) as e:
        print(f"flax_to_onnx: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    found = {}

    def verify(path):
        found.update(onnx_export.parity(model, path, images))
        if found["max_abs_log_prob_diff"] > MAX_LOG_PROB_DIFF or found["same_class"] < MIN_SAME_CLASS:
            raise ExportMismatch(f"the ONNX graph differs from the model (max |log-prob diff| "
                                 f"{found['max_abs_log_prob_diff']:.2e}, {found['same_class']:.2%} of patches the "
                                 f"same class; needs <= {MAX_LOG_PROB_DIFF:g} and >= {MIN_SAME_CLASS:.1%}); "
                                 f"{args.out} not written")

    try:
        onnx_export.write(model, r, args.out, overwrite=args.overwrite, inputs=inputs, verify=verify)
    except ExportMismatch as e:
        print(f"flax_to_onnx: error: {e}", file=sys.stderr)
        return 1
    except OutputRefused as e:
        print(f"flax_to_onnx: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except OSError as e:
        print(f"flax_to_onnx: error: cannot write {args.out}: {e.strerror or e}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"wrote {args.out}: {backbones.name(model.config.backbone)} at {r}x{r}, {len(model.class_names)} classes; "
          f"against segmenter.log_probs on {len(images)} frames: max |log-prob diff| "
          f"{found['max_abs_log_prob_diff']:.1e}, {found['same_class']:.2%} of {found['patches']} patches the same "
          "class")
    return 0


if __name__ == "__main__":
    sys.exit(main())
