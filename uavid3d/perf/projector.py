"""``uavid3d perf projector``: the shared z-buffer projector on a GDEM-tile-sized cloud next to
the plain numpy z-buffer (``project.zbuffer_reference``), measured in the same run."""

from __future__ import annotations

import numpy as np

from ..camera import Camera, look_at
from ..project import project_points, zbuffer_reference
from .core import benchmark, median_ms

__all__ = ["gdem_like_tile"]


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
