"""Analytic scenes with exact depth and ground truth, for tests and ``uavid3d perf``: a ground
plane (optionally sloped) with box buildings, ray-cast per pixel centre (no rasterisation, so
depth and the ground mask are exact), and relative predictions made from them.

These are independent of the synthetic world (``uavid3d.synth``) on purpose: their truth is a
closed form (ray/plane and ray/box intersections), not a renderer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..camera import Camera, camera_center

__all__ = ["Box", "AnalyticScene", "city", "render", "pixel_points", "ssi_prediction"]


@dataclass(frozen=True)
class Box:
    """Axis-aligned box standing on the ground: footprint [x0, x1] x [y0, y1], ``height`` above
    the ground at its centre (the base reaches 50 m below, so slopes never show a gap)."""

    x0: float
    y0: float
    x1: float
    y1: float
    height: float


@dataclass(frozen=True)
class AnalyticScene:
    """Ground ``z = z0 + sx * x + sy * y`` and boxes."""

    z0: float = 0.0
    slope: tuple[float, float] = (0.0, 0.0)
    boxes: tuple[Box, ...] = field(default_factory=tuple)

    def ground_z(self, x, y):
        return self.z0 + self.slope[0] * np.asarray(x) + self.slope[1] * np.asarray(y)


def city(seed: int = 0, n: int = 40, extent: float = 300.0, hmin: float = 6.0,
         hmax: float = 25.0, slope=(0.0, 0.0), z0: float = 0.0, y0: float = 0.0) -> AnalyticScene:  # fmt: skip
    """Random boxes (8-25 m footprints) over x in [-extent, extent], y in [y0, y0 + 2 extent]."""
    rng = np.random.default_rng(seed)
    boxes = []
    for _ in range(n):
        x = rng.uniform(-extent, extent)
        y = rng.uniform(y0, y0 + 2 * extent)
        w, h = rng.uniform(8, 25, 2)
        boxes.append(Box(x, y, x + w, y + h, rng.uniform(hmin, hmax)))
    return AnalyticScene(z0, tuple(slope), tuple(boxes))


def render(camera: Camera, cam_from_world, scene: AnalyticScene) -> tuple[np.ndarray, np.ndarray]:
    """Exact z-depth (H, W) float64 (0 = sky) and ground mask (H, W) bool at pixel centres."""
    T = np.asarray(cam_from_world, np.float64)
    R = T[:3, :3]
    C = camera_center(T)
    r = camera.rays().reshape(-1, 3) @ R  # world direction per unit z-depth
    n = np.array([-scene.slope[0], -scene.slope[1], 1.0])
    den = r @ n
    num = scene.z0 - C @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = num / den
    best = np.where((lam > 0) & np.isfinite(lam), lam, np.inf)
    ground = np.isfinite(best)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / r
    for b in scene.boxes:
        zc = float(scene.ground_z((b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2))
        lo = np.array([b.x0, b.y0, zc - 50.0])
        hi = np.array([b.x1, b.y1, zc + b.height])
        with np.errstate(invalid="ignore"):
            t1 = (lo - C) * inv
            t2 = (hi - C) * inv
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= tmin) & (tmax > 0)
        tb = np.where(hit, np.maximum(tmin, 0), np.inf)
        closer = tb < best
        best = np.where(closer, tb, best)
        ground &= ~closer
    depth = np.where(np.isfinite(best), best, 0.0).reshape(camera.height, camera.width)
    return depth, ground.reshape(camera.height, camera.width) & (depth > 0)


def pixel_points(camera: Camera, cam_from_world, depth, mask=None) -> np.ndarray:
    """World points seen at the pixel centres (where ``depth > 0`` and ``mask``)."""
    return camera.backproject_world(depth, cam_from_world, mask=mask)


def ssi_prediction(depth, *, scale: float, shift: float, noise: float = 0.0,
                   smooth_noise: float = 0.0, seed: int = 0) -> np.ndarray:  # fmt: skip
    """A relative disparity ``rel`` with ``scale * rel + shift = 1 / depth`` (sky: the value
    of disparity 0), plus optional multiplicative pixel noise and a smooth low-frequency warp
    (relative amplitudes), like a scale- and shift-invariant model. float32."""
    d = np.asarray(depth, np.float64)
    disp = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
    rng = np.random.default_rng(seed)
    if smooth_noise:
        H, W = d.shape
        yy, xx = np.mgrid[0:H, 0:W] / max(H, W)
        ph = rng.uniform(0, 2 * np.pi, 4)
        warp = (np.sin(2.1 * np.pi * xx + ph[0]) * np.cos(1.3 * np.pi * yy + ph[1])
                + 0.5 * np.sin(3.7 * np.pi * yy + ph[2]))  # fmt: skip
        disp = disp * (1 + smooth_noise * warp)
    if noise:
        disp = disp * (1 + noise * rng.standard_normal(disp.shape))
    return ((disp - shift) / scale).astype(np.float32)
