"""`auto` by measurement: how a pilot runs fastest on this machine (compute dtype, attention implementation).

    from vitjax import fastest
    choice = fastest.choose(model, resolution=240)   # {"compute_dtype": None | "bfloat16", "attention": "jax" |
                                                     #  "ffi", "ms": {candidate: median ms}, "cached": bool}
    pilot = nav.pilot(model, resolution=240, compute_dtype=choice["compute_dtype"], attention=choice["attention"])
    choice = fastest.resolve(model, 240, compute_dtype="auto", attention="jax")   # a driving CLI's two flags

`resolve` is what `nav.run` and `nav.evaluate` call for --compute-dtype / --attention: a flag that names a value
fixes it, and `auto` measures among the candidates the fixed flags leave (none to measure when one is left).

Each candidate (float32 or bf16 matmuls, each with the JAX attention or, where it builds, the fused C++ attention
kernel) runs `nav.step` on a blank 480x640 camera frame: one call to compile, then `rounds` rounds of a
short burst, candidates interleaved round by round so that a change in the machine's load hits all of them;
the fastest median wins. The answer is cached (`$VITJAX_KERNEL_CACHE`/fastest.json, default
~/.cache/vitjax/kernels) by the model's architecture, the resolution, the jax version, vitjax's sources (the
Python and the kernel's C++) and the CPU's flags: a later run on the same machine and code reuses it; another
machine, or a changed vitjax, measures again. Off the CPU the
kernel is not a candidate.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from vitjax import backbones, nav
from vitjax.kernels import attention_ffi, build

CANDIDATES = {"float32": (None, "jax"), "bfloat16": ("bfloat16", "jax"), "float32+ffi": (None, "ffi"),
              "bfloat16+ffi": ("bfloat16", "ffi")}
DTYPE_FLAGS = ("auto", "float32", "bfloat16")  # what a driving CLI's --compute-dtype takes
ATTENTION_FLAGS = ("auto", "jax", "ffi")  # and its --attention
FRAME_SHAPE = (480, 640, 3)


PACKAGE = Path(__file__).resolve().parent


def code_digest() -> str:
    """A hash of the code every candidate runs (vitjax's Python sources and the kernel's C++): a changed lowering
    (a new vitjax) measures again rather than trusting another version's timings."""
    h = hashlib.sha256()
    for path in sorted([*PACKAGE.rglob("*.py"), build.HERE / f"{attention_ffi.KERNEL}.cc"]):
        h.update(path.relative_to(PACKAGE).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]


def _key(model, resolution: int, among) -> str:
    parts = [repr(model.config), str(resolution), jax.__version__, jax.default_backend(), build.cpu_flags(),
             code_digest(), ",".join(sorted(among))]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:24]


def _cache_file():
    return build.cache_dir() / "fastest.json"


def _read_cache() -> dict:
    try:
        with open(_cache_file()) as f:
            data = json.load(f)
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _write_cache(key: str, entry: dict) -> None:
    path = _cache_file()
    path.parent.mkdir(parents=True, exist_ok=True)
    data = _read_cache() | {key: entry}
    fd, tmp = tempfile.mkstemp(prefix="fastest", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1)
    os.replace(tmp, path)


def candidates(model=None) -> dict:
    """The candidates this machine can run for `model`: the kernel only where it builds (and the backend is the
    CPU), and only for a model with attention (a ViT; for a CNN the kernel would change nothing)."""
    kernel = attention_ffi.available() and (model is None or backbones.is_vit(model.config.backbone))
    return {k: v for k, v in CANDIDATES.items() if v[1] != "ffi" or kernel}


def measure(model, resolution: int, rounds: int = 5, burst_s: float = 0.2, among=None) -> dict:
    """Median ms per nav.step of each candidate (of `among`, default all this machine runs), interleaved round by
    round."""
    frame = jax.device_put(np.zeros(FRAME_SHAPE, np.uint8))
    steps = {}
    for name, (dtype, attention) in candidates().items():
        if among is not None and name not in among:
            continue
        pilot = nav.pilot(model, resolution=resolution, compute_dtype=dtype, attention=attention)
        phi = nav.initial_state(pilot)
        steps[name] = (pilot, phi)
        jax.block_until_ready(nav.step(pilot, frame, phi))  # compile
    times = {name: [] for name in steps}
    for _ in range(rounds):
        for name, (pilot, phi) in steps.items():
            n, t0 = 0, time.perf_counter()
            while n == 0 or time.perf_counter() - t0 < burst_s:
                jax.block_until_ready(nav.step(pilot, frame, phi))
                n += 1
            times[name].append((time.perf_counter() - t0) / n)
    return {name: round(1e3 * float(np.median(t)), 3) for name, t in times.items()}


def choose(model, resolution: int, rounds: int = 5, among=None) -> dict:
    """The fastest candidate (of `among`, default all) for `model` at `resolution` on this machine (measured once,
    then cached)."""
    among = sorted(candidates(model) if among is None else among)
    key = _key(model, resolution, among)
    cached = _read_cache().get(key)
    if isinstance(cached, dict) and cached.get("winner") in among:
        ms, winner, was_cached = cached.get("ms", {}), cached["winner"], True
    else:
        ms = measure(model, resolution, rounds, among=among)
        winner, was_cached = min(ms, key=ms.get), False
        _write_cache(key, {"winner": winner, "ms": ms})
    dtype, attention = CANDIDATES[winner]
    return {"compute_dtype": dtype, "attention": attention, "winner": winner, "ms": ms, "cached": was_cached}


def pool(compute_dtype: str = "auto", attention: str = "auto", model=None) -> list[str]:
    """The CANDIDATES names a driving CLI's --compute-dtype and --attention leave for `model` (a flag that names a
    value fixes it); ValueError (one line) for an unknown value. An explicit --attention ffi stays a candidate
    where the kernel cannot build: the pilot then runs the JAX attention and attention_ffi.status() says so."""
    if compute_dtype not in DTYPE_FLAGS:
        raise ValueError(f"--compute-dtype must be one of {', '.join(DTYPE_FLAGS)}, got {compute_dtype!r}")
    if attention not in ATTENTION_FLAGS:
        raise ValueError(f"--attention must be one of {', '.join(ATTENTION_FLAGS)}, got {attention!r}")
    return [name for name, (d, a) in (CANDIDATES if attention == "ffi" else candidates(model)).items()
            if compute_dtype in ("auto", d or "float32") and attention in ("auto", a)]


def resolve(model, resolution: int | None, compute_dtype: str = "auto", attention: str = "auto") -> dict:
    """A driving CLI's --compute-dtype and --attention as a pilot's arguments, plus what decided them:
    {"compute_dtype": None | "bfloat16", "attention": "jax" | "ffi", "winner": a CANDIDATES name,
     "chosen_by": "flags" | "measured" | "cached", "ms": {candidate: median ms} (empty when nothing was timed)};
    the fastest of `pool(compute_dtype, attention)`, timed only when more than one is left."""
    among = pool(compute_dtype, attention, model)
    if len(among) == 1:
        d, a = CANDIDATES[among[0]]
        return {"compute_dtype": d, "attention": a, "winner": among[0], "chosen_by": "flags", "ms": {}}
    choice = choose(model, model.resolution if resolution is None else resolution, among=among)
    return {"compute_dtype": choice["compute_dtype"], "attention": choice["attention"], "winner": choice["winner"],
            "chosen_by": "cached" if choice["cached"] else "measured", "ms": choice["ms"]}


def summary(choice: dict) -> str:
    """One line for a CLI's log: which candidate runs and why."""
    if choice["chosen_by"] == "flags":
        return f"runs {choice['winner']} (as the flags say)"
    times = ", ".join(f"{k} {v:.1f} ms" for k, v in sorted(choice["ms"].items(), key=lambda kv: kv[1]))
    return f"runs {choice['winner']}, the fastest here ({choice['chosen_by']}: {times})"
