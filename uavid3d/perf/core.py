"""``uavid3d perf``: figures for the hot paths, each next to a baseline measured in the same run.

Benchmarks register themselves with :func:`benchmark`; a benchmark returns a dict of figures
(times in milliseconds, medians of repeated runs) and, where it has one, ``ratio`` =
baseline / candidate. Runs are pinned to one core (BLAS, OpenCV and OpenMP threads = 1), since
the targets are per-core figures.
"""

from __future__ import annotations

import importlib
import os
import time
from collections.abc import Callable

import numpy as np

__all__ = ["benchmark", "run", "median_ms", "median_cpu_ms", "PROVIDERS"]

_BENCHMARKS: dict[str, Callable[..., dict]] = {}
# Modules whose import registers the benchmarks, in the order `perf` runs and prints them.
PROVIDERS: list[str] = ["uavid3d.perf.projector", "uavid3d.perf.scaling", "uavid3d.perf.loader",
                        "uavid3d.perf.models", "uavid3d.perf.video", "uavid3d.perf.mvs",
                        "uavid3d.perf.evaluation", "uavid3d.perf.matching"]


def benchmark(name: str):
    """Decorator: register ``fn(repeat: int) -> dict`` under ``name``."""

    def deco(fn):
        _BENCHMARKS[name] = fn
        return fn

    return deco


def median_ms(fn: Callable[[], object], repeat: int, warmup: int = 2) -> float:
    """Median wall time of ``fn()`` in milliseconds over ``repeat`` runs after ``warmup``."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3)


def median_cpu_ms(fn, repeat: int, warmup: int = 1) -> float:
    """Median CPU time of ``fn()`` (``time.process_time``) in ms: on a shared machine the wall
    clock also counts other jobs' time slices, the process clock only this (single-threaded)
    run. :func:`median_ms` is the wall-clock figure."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        ts.append(time.process_time() - t0)
    return float(np.median(ts) * 1e3)


def _pin_one_core():
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)
    try:
        from threadpoolctl import threadpool_limits

        return threadpool_limits(1)
    except ImportError:  # threadpoolctl comes with scipy/scikit stacks; figures are then noisier
        return None


def run(names: list[str] | None = None, repeat: int = 30) -> dict[str, dict]:
    """Figures of the named benchmarks (default: all), in registration order."""
    for mod in PROVIDERS:
        importlib.import_module(mod)
    unknown = set(names or []) - set(_BENCHMARKS)
    if unknown:
        from ..errors import InputError

        raise InputError(f"unknown benchmark(s) {sorted(unknown)}; known: {sorted(_BENCHMARKS)}")
    limiter = _pin_one_core()
    try:
        return {n: _BENCHMARKS[n](repeat) for n in (names or list(_BENCHMARKS))}
    finally:
        if limiter is not None:
            limiter.unregister()
