"""What a convert.flax_to_onnx file holds besides its graph, and how it is read back (the `onnx` package only:
no torch, so a robot's runtime can read it; convert/onnx_export.py writes it).

    input  "image"      (1, 3, R, R) float32, normalised as vitjax/preprocess.py
    output "labels"     (N,) int64 class ids, N = (R/8)^2 patches in row-major order
    output "log_probs"  (N, C) float32
    metadata_props: vitjax_onnx (FORMAT), resolution, class_names (JSON list), backbone, source (JSON)
"""

from __future__ import annotations

import json
from pathlib import Path

FORMAT_KEY, FORMAT = "vitjax_onnx", "1"
INPUT = "image"
OUTPUTS = ("labels", "log_probs")


class OnnxModelError(ValueError):
    """A file that is not a convert.flax_to_onnx export of this format: one line naming it and the problem."""


def read_metadata(path: Path) -> dict:
    """{"resolution": int, "class_names": [...], "backbone": str} of a convert.flax_to_onnx file; OnnxModelError
    for a missing file, a file that is not ONNX, or an ONNX file without (or with damaged) vitjax metadata."""
    import onnx

    try:
        props = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    except FileNotFoundError:
        raise OnnxModelError(f"{path} does not exist") from None
    except Exception as e:  # noqa: BLE001  (protobuf's DecodeError and the like: not an ONNX file)
        raise OnnxModelError(f"{path} is not an ONNX file ({type(e).__name__})") from None
    if props.get(FORMAT_KEY) != FORMAT:
        raise OnnxModelError(f"{path} is not an ONNX file written by python -m convert.flax_to_onnx (no "
                             f"{FORMAT_KEY} {FORMAT} metadata)")
    try:
        return {"resolution": int(props["resolution"]), "class_names": json.loads(props["class_names"]),
                "backbone": props.get("backbone", "?")}
    except (KeyError, ValueError) as e:
        raise OnnxModelError(f"{path}: damaged vitjax metadata ({type(e).__name__}: {e})") from None
