"""Build and load the project's C++ kernels for the host CPU, once per source, compiler flags and CPU.

    from vitjax.kernels import build
    lib = build.load("attention_cpu")      # ctypes.CDLL, or None when it cannot be built here
    build.status("attention_cpu")          # one line: which path runs and why

The shared library is compiled with the system C++ compiler (`$CXX`, else g++ or c++) for this CPU
(-march=native, plus any flags in `$VITJAX_KERNEL_FLAGS`: e.g. "-mno-avx512f" builds the AVX2 path on an
AVX-512 CPU) against XLA's FFI headers that jaxlib ships (jax.ffi.include_dir()), into a cache keyed by the
source's hash, the flags, jaxlib's version and the CPU's flags (`$VITJAX_KERNEL_CACHE`, default
~/.cache/vitjax/kernels), written atomically, so two processes building at once both end with a whole file.
When no compiler is found or the build fails, `load` returns None and `status` says why: the caller falls back
to the JAX implementation.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno")


def flags() -> tuple[str, ...]:
    """FLAGS and the extra ones `$VITJAX_KERNEL_FLAGS` asks for."""
    return FLAGS + tuple(os.environ.get("VITJAX_KERNEL_FLAGS", "").split())
_failures: dict[str, str] = {}


def compiler() -> str | None:
    """The C++ compiler to use: $CXX if set (an empty value means none), else g++, else c++."""
    if "CXX" in os.environ:
        return shutil.which(os.environ["CXX"]) if os.environ["CXX"] else None
    return shutil.which("g++") or shutil.which("c++")


def cpu_flags(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's feature flags (what -march=native compiles for), '' where they cannot be read."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("flags"):
                    return " ".join(sorted(line.split(":", 1)[1].split()))
    except OSError:
        pass
    return ""


def cache_dir() -> Path:
    return Path(os.environ.get("VITJAX_KERNEL_CACHE") or Path.home() / ".cache" / "vitjax" / "kernels")


def library_path(name: str, cxx: str) -> Path:
    import jaxlib

    source = (HERE / f"{name}.cc").read_bytes()
    key = hashlib.sha256(b"\0".join([source, " ".join(flags()).encode(), cxx.encode(),
                                     jaxlib.__version__.encode(), cpu_flags().encode()])).hexdigest()[:16]
    return cache_dir() / f"{name}-{key}.so"


def _compile(name: str, cxx: str, out: Path) -> None:
    import jax

    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=out.name, suffix=".tmp", dir=out.parent)
    os.close(fd)
    try:
        cmd = [cxx, *flags(), f"-I{jax.ffi.include_dir()}", str(HERE / f"{name}.cc"), "-o", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["no output"])[-1]
            raise RuntimeError(f"{Path(cxx).name} failed: {last}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@functools.lru_cache(maxsize=None)
def load(name: str):
    """The kernel library `name` (vitjax/kernels/NAME.cc) built for this CPU, or None (see `status`)."""
    cxx = compiler()
    if cxx is None:
        _failures[name] = "no C++ compiler found (set CXX or install g++)"
        return None
    path = library_path(name, cxx)
    try:
        if not path.exists():
            _compile(name, cxx, path)
        return ctypes.cdll.LoadLibrary(str(path))
    except (OSError, RuntimeError, subprocess.TimeoutExpired) as e:
        _failures[name] = str(e).splitlines()[0] if str(e) else type(e).__name__
        return None


def status(name: str) -> str:
    """One line: whether the kernel runs here, and if not why."""
    lib = load(name)
    if lib is not None:
        return f"{name}: C++ kernel built for this CPU ({library_path(name, compiler()).name})"
    return f"{name}: JAX fallback ({_failures.get(name, 'not built')})"
