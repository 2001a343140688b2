"""Keep freed host memory for reuse, so that a per-frame function does not page-fault its temporaries every call.

    from vitjax import host_memory
    host_memory.reuse_freed_memory()   # once per process; nav.pilot() calls it
    host_memory.status()               # one line for logs and results JSONs

XLA:CPU takes each execution's temporaries from malloc (tens of MB for a ViT at 480). glibc serves a block above
its mmap threshold (adaptive, at most 32 MB) with fresh pages and unmaps it on free, so every frame pays a page
fault per 4 KB page of the buffer before the first matmul can write it. Raising the mmap and trim thresholds
(mallopt) keeps those blocks in the heap, and the next frame reuses them. This is process-wide and changes no
result, only where freed memory goes; it needs glibc (elsewhere it does nothing and `status` says so).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
KEEP_BYTES = 2**31 - 1  # blocks up to this size stay in the heap, and the heap is never trimmed below it


@functools.lru_cache(maxsize=None)
def reuse_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds (once per process); False where there is no glibc mallopt."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, KEEP_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD, KEEP_BYTES))


def status() -> str:
    """One line: whether freed host memory is kept for reuse in this process."""
    if reuse_freed_memory.cache_info().currsize == 0:
        return "host memory: glibc defaults (reuse_freed_memory not called)"
    if reuse_freed_memory():
        return "host memory: freed blocks kept for reuse (glibc mmap and trim thresholds raised)"
    return "host memory: no glibc mallopt here, allocator defaults"
