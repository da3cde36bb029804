"""``uavid3d perf``: figures for the hot paths, each next to a baseline measured in the same run.

Benchmarks register themselves with :func:`benchmark`; a benchmark returns a dict of figures
(times in milliseconds, medians of repeated runs) and, where it has one, ``ratio`` =
baseline / candidate. Runs are pinned to one core (BLAS, OpenCV and OpenMP threads = 1), since
the targets are per-core figures.
"""

from __future__ import annotations

import importlib
import json
import os
import time
from collections.abc import Callable

import numpy as np

__all__ = ["benchmark", "run", "median_ms", "register"]

_BENCHMARKS: dict[str, Callable[..., dict]] = {}
# Modules whose import registers more benchmarks (kept here so `perf` finds them all).
PROVIDERS: list[str] = ["uavid3d.scaling.perf", "uavid3d.data.perf"]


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


def gdem_like_tile(n: int = 221_000, area_km2: float = 4.8, seed: int = 0) -> np.ndarray:
    """A GDEM-tile-sized cloud like the paper's timing set-up (221k densified points over
    4.8 km^2): rolling terrain around the origin, float32 (shifted coordinates)."""
    rng = np.random.default_rng(seed)
    half = 500.0 * np.sqrt(area_km2)
    xy = rng.uniform(-half, half, (n, 2))
    z = 8 * np.sin(xy[:, 0] / 170) * np.cos(xy[:, 1] / 230) + rng.normal(0, 1.0, n)
    return np.c_[xy, z].astype(np.float32)


@benchmark("projector")
def _bench_projector(repeat: int) -> dict:
    from .camera import Camera, look_at
    from .project import project_points, zbuffer_reference

    pts = gdem_like_tile()
    cam = Camera.from_fov(70.0, 1024, 512)
    # UAVid-like view: 45 m above ground, 45 degree pitch.
    T = look_at([0.0, 0.0, 45.0], [0.0, 45.0, 0.0])
    pts64 = pts.astype(np.float64)
    t_fast = median_ms(lambda: project_points(pts, cam, T), repeat)
    t_f64 = median_ms(lambda: project_points(pts64, cam, T), repeat)
    t_base = median_ms(lambda: zbuffer_reference(pts64, cam, T), max(5, repeat // 4))
    # Same arithmetic (float64) -> the same pixels; the float32 path may differ at pixel borders.
    same = bool(np.array_equal(project_points(pts64, cam, T), zbuffer_reference(pts64, cam, T)))
    return {
        "points": len(pts),
        "image": "512x1024",
        "projector_ms": round(t_fast, 3),  # float32 cloud, as GDEM tiles are stored
        "projector_float64_ms": round(t_f64, 3),
        "numpy_baseline_ms": round(t_base, 3),
        "ratio": round(t_base / t_fast, 2),
        "identical_to_baseline_float64": same,
    }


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
    for mod in PROVIDERS:
        importlib.import_module(mod)
    unknown = set(names or []) - set(_BENCHMARKS)
    if unknown:
        from .errors import InputError

        raise InputError(f"unknown benchmark(s) {sorted(unknown)}; known: {sorted(_BENCHMARKS)}")
    limiter = _pin_one_core()
    try:
        return {n: _BENCHMARKS[n](repeat) for n in (names or list(_BENCHMARKS))}
    finally:
        if limiter is not None:
            limiter.unregister()


def register(sub) -> None:
    p = sub.add_parser(
        "perf",
        help="time the hot paths against baselines measured in the same run",
        description="Time the hot paths (median of repeated runs, one core) next to a baseline "
        "measured in the same run, and print the ratio.",
    )
    p.add_argument("names", nargs="*", help="benchmarks to run (default: all)")
    p.add_argument("--repeat", type=int, default=30, help="timed runs per figure (default 30)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=_main)


def _main(args) -> int:
    res = run(args.names or None, repeat=args.repeat)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for name, figs in res.items():
            print(f"[{name}]")
            for k, v in figs.items():
                print(f"  {k:28s} {v}")
    return 0
