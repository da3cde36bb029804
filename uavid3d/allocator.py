"""glibc's allocator set to keep freed memory for reuse (``mallopt``), for processes that score
frames: every metric, scaling method and mask of a frame makes NumPy temporaries of 1-2 MB
(one float64 value per valid pixel), and with glibc's defaults each one is a fresh ``mmap``
that is returned to the OS when freed, so every allocation page-faults anew. Measured on the
2-core machine: ``metrics._metrics`` on 170k pixels 15 ms -> 6.4 ms, one evaluation of 24
frames with the demo's methods 10.6 s -> 7.0 s; the synthesis and the dense sweep (big
arrays, OpenCV, open3d) do not change. No library we use exposes this (NumPy's allocator hooks
replace the allocator, they do not tune it), hence ctypes. A no-op off glibc."""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1  # malloc.h
_M_MMAP_THRESHOLD = -3
_done = False


def keep_freed_memory(mmap_mb: int = 64, trim_mb: int = 256) -> bool:
    """Serve blocks under ``mmap_mb`` from the heap and keep up to ``trim_mb`` of freed heap
    for reuse (this process, from now on; idempotent). Returns whether glibc took it."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others: keep their defaults
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _done = mallopt(_M_MMAP_THRESHOLD, mmap_mb << 20) == 1 and mallopt(_M_TRIM_THRESHOLD, trim_mb << 20) == 1
    return _done
