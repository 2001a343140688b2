"""Message framing shared by the simulator client (main venv) and server (simulator venv).

Stdlib + numpy only, and nothing that differs between numpy 1.23 (simulator venv) and 2.x (main venv).

One message on the wire:
    4 bytes  big-endian length N of the JSON header
    N bytes  JSON header (a dict); header["arrays"] = [[name, dtype_str, shape], ...]
    then the raw C-order bytes of each listed array, in that order (sizes follow from dtype and shape).

Requests are {"cmd": name, ...args}; replies are {"ok": true, ...} or {"ok": false, "error": one line}.
Frames travel as uint8 (H, W, 3) arrays and label maps as uint8 (H, W) arrays, never as JSON lists.
"""
from __future__ import annotations

import json
import struct
from typing import Callable

import numpy as np

_LEN = struct.Struct(">I")
MAX_HEADER = 1 << 24  # a header above 16 MiB means the stream is out of sync, not a real message


def encode(header: dict, arrays: dict[str, np.ndarray] | None = None) -> bytes:
    """Serialise a header dict plus named arrays into one message."""
    arrays = {k: np.ascontiguousarray(v) for k, v in (arrays or {}).items()}
    header = dict(header, arrays=[[k, v.dtype.str, list(v.shape)] for k, v in arrays.items()])
    raw = json.dumps(header, separators=(",", ":")).encode()
    return b"".join([_LEN.pack(len(raw)), raw] + [v.tobytes() for v in arrays.values()])


def decode(read_exact: Callable[[int], bytes]) -> tuple[dict, dict[str, np.ndarray]]:
    """Read one message with `read_exact(n) -> exactly n bytes` (it raises on EOF or timeout)."""
    (n,) = _LEN.unpack(read_exact(_LEN.size))
    if n > MAX_HEADER:
        raise ValueError(f"protocol out of sync: header length {n}")
    header = json.loads(read_exact(n).decode())
    arrays = {}
    for name, dtype, shape in header.pop("arrays", []):
        dt = np.dtype(dtype)
        size = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        # bytearray: a writable copy, so callers may modify frames in place.
        arrays[name] = np.frombuffer(bytearray(read_exact(size)), dtype=dt).reshape(shape)
    return header, arrays
