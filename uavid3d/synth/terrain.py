"""The terrain of the synthetic world: an analytic height field (hills, roughness, designed lake
basins), its triangulated grid (the exact DTM) and the flat water over each basin."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import materials as M
from .meshes import MAP_XY

__all__ = ["Terrain", "HeightField", "make_heightfield", "make_terrain", "add_lake"]


@dataclass
class Terrain:
    """Analytic height function sampled on a regular grid; the grid's triangulation (cells
    split along the (i, j)-(i+1, j+1) diagonal) *is* the terrain surface."""

    x0: float
    y0: float
    step: float
    H: np.ndarray  # (ny, nx) orthometric heights at x0 + i*step, y0 + j*step

    @property
    def nx(self):
        return self.H.shape[1]

    @property
    def ny(self):
        return self.H.shape[0]

    @property
    def extent(self):
        return (self.x0, self.y0, self.x0 + (self.nx - 1) * self.step,
                self.y0 + (self.ny - 1) * self.step)  # fmt: skip

    def height(self, x, y) -> np.ndarray:
        """Exact height of the triangulated grid (NaN outside)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        gx = (x - self.x0) / self.step
        gy = (y - self.y0) / self.step
        inside = (gx >= 0) & (gy >= 0) & (gx <= self.nx - 1) & (gy <= self.ny - 1)
        i = np.clip(np.floor(gx).astype(np.int64), 0, self.nx - 2)
        j = np.clip(np.floor(gy).astype(np.int64), 0, self.ny - 2)
        fx = gx - i
        fy = gy - j
        ha = self.H[j, i]
        hb = self.H[j, i + 1]
        hc = self.H[j + 1, i]
        hd = self.H[j + 1, i + 1]
        lower = fy <= fx  # triangle (a, b, d)
        h = np.where(
            lower, ha + fx * (hb - ha) + fy * (hd - hb), ha + fy * (hc - ha) + fx * (hd - hc)
        )
        return np.where(inside, h, np.nan)

    def mesh(self):
        X, Y = np.meshgrid(self.x0 + self.step * np.arange(self.nx),
                           self.y0 + self.step * np.arange(self.ny))  # fmt: skip
        V = np.stack([X.ravel(), Y.ravel(), self.H.ravel()], axis=1)
        idx = np.arange(self.nx * self.ny).reshape(self.ny, self.nx)
        a = idx[:-1, :-1].ravel()
        b = idx[:-1, 1:].ravel()
        c = idx[1:, :-1].ravel()
        d = idx[1:, 1:].ravel()
        F = np.concatenate([np.c_[a, b, d], np.c_[a, d, c]])
        # smooth normals from the grid gradient
        gy, gx = np.gradient(self.H, self.step)
        VN = np.stack([-gx.ravel(), -gy.ravel(), np.ones(gx.size)], axis=1)
        VN /= np.linalg.norm(VN, axis=1, keepdims=True)
        return V, F, VN


@dataclass
class HeightField:
    """The analytic terrain: hills + roughness + an optional lake basin."""

    base: float
    modes: np.ndarray  # (K, 4): amplitude, wavelength, direction angle, phase
    lakes: list = field(default_factory=list)  # dicts: cx, cy, R, depth, harm (3, 2)

    def __call__(self, x, y, carve: bool = True):
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        h = np.full(np.broadcast(x, y).shape, self.base)
        for A, lam, ang, ph in self.modes:
            h += A * np.cos(2 * np.pi * (x * np.cos(ang) + y * np.sin(ang)) / lam + ph)
        for lk in self.lakes:
            dx, dy = x - lk["cx"], y - lk["cy"]
            r = np.hypot(dx, dy)
            # a gentle valley around the lake
            h -= lk["bowl"] * np.exp(-0.5 * (r / (2.2 * lk["R"])) ** 2)
            if carve:
                # inside the basin the terrain is replaced by a designed one: a bowl of depth
                # `depth` below the target level T, a bank rising 8 m per radius outside; the
                # blend back to the hills starts beyond 1.2 R, so the shoreline is where
                # the design puts it (q ~ 0.94), whatever the hills do
                q = r / self.lake_radius(lk, np.arctan2(dy, dx))
                s = np.where(q < 1, -lk["depth"] * (1 - q**2), 8.0 * (q - 1))
                wgt = np.exp(-((q / 1.45) ** 6))
                h = h * (1 - wgt) + (lk["T"] + s) * wgt
        return h

    @staticmethod
    def lake_radius(lk, theta):
        R = lk["R"]
        for k, (a, ph) in enumerate(lk["harm"], start=2):
            R = R * (1 + a * np.cos(k * theta + ph))
        return R


def make_heightfield(t, areas, trng) -> tuple[HeightField, list[dict]]:
    """Hills and roughness of ``t`` (a ``TerrainSpec``) plus a lake basin in every area that
    asks for one; draws from ``trng`` (the "terrain" stream) in a fixed order."""
    modes = []
    for w, lf in ((1.0, 1.0), (0.55, 0.63), (0.4, 1.5), (0.25, 0.41)):
        modes.append((t.hill_amplitude_m * w, t.hill_wavelength_m * lf,
                      trng.uniform(0, np.pi), trng.uniform(0, 2 * np.pi)))  # fmt: skip
    for _ in range(6):
        modes.append((t.roughness_m * trng.uniform(0.5, 1.0), trng.uniform(40, 120),
                      trng.uniform(0, np.pi), trng.uniform(0, 2 * np.pi)))  # fmt: skip
    hf = HeightField(t.base_height_m, np.array(modes))
    lakes = []
    for ar in areas:
        if ar.spec.lake:
            lakes.append(_lake(hf, ar, t, trng))
    return hf, lakes


def _lake(hf: HeightField, ar, t, trng) -> dict:
    R = ar.spec.lake_radius_m
    lk = {"cx": ar.cx + trng.uniform(-8, 8), "cy": ar.cy + trng.uniform(-8, 8),
          "R": R / 0.94, "depth": 9.0, "bowl": 0.6 * t.hill_amplitude_m,
          "harm": np.array([[trng.uniform(0.05, 0.12), trng.uniform(0, 6.3)],
                            [trng.uniform(0.03, 0.08), trng.uniform(0, 6.3)]])}  # fmt: skip
    hf.lakes.append(lk)
    # the design level: the lowest terrain around the basin, so the lake sits in a
    # valley and no ground outside the basin lies below the water level
    th = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    for ring in (1.2, 1.45, 1.7, 2.0):
        rr = ring * HeightField.lake_radius(lk, th)
        hr = hf(lk["cx"] + rr * np.cos(th), lk["cy"] + rr * np.sin(th), carve=False)
        lk["T"] = float(min(lk.get("T", np.inf), hr.min()))
    lk["level"] = lk["T"] - 1.0
    return lk


def make_terrain(hf: HeightField, areas, step: float, margin: float) -> Terrain:
    """``hf`` sampled every ``step`` metres over the areas plus ``margin`` on every side."""
    x0 = min(a.cx - a.half for a in areas) - margin
    y0 = min(a.cy - a.half for a in areas) - margin
    x1 = max(a.cx + a.half for a in areas) + margin
    y1 = max(a.cy + a.half for a in areas) + margin
    nx = int(np.ceil((x1 - x0) / step)) + 1
    ny = int(np.ceil((y1 - y0) / step)) + 1
    X, Y = np.meshgrid(x0 + step * np.arange(nx), y0 + step * np.arange(ny))
    return Terrain(x0, y0, step, hf(X, Y))


def add_lake(acc, hf, terrain, lk):
    """Flat water over the basin: grid cells with a vertex below the level, inside the basin
    (q < 1.15, where the designed terrain is still below the bank)."""
    R = lk["R"] * (1 + np.abs(lk["harm"][:, 0]).sum()) * 1.3
    step = terrain.step
    xs = np.arange(lk["cx"] - R, lk["cx"] + R + step, step)
    ys = np.arange(lk["cy"] - R, lk["cy"] + R + step, step)
    X, Y = np.meshgrid(xs, ys)
    below = terrain.height(X, Y) < lk["level"] + 0.05
    ny, nx = X.shape
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    bl = below.ravel()
    cell = (bl[a] | bl[b] | bl[c] | bl[d]).ravel()
    dx, dy = X - lk["cx"], Y - lk["cy"]
    q = (np.hypot(dx, dy) / HeightField.lake_radius(lk, np.arctan2(dy, dx))).ravel()
    cell &= q[a.ravel()] < 1.15
    a, b, c, d = a.ravel()[cell], b.ravel()[cell], c.ravel()[cell], d.ravel()[cell]
    F = np.concatenate([np.c_[a, b, d], np.c_[a, d, c]])
    V = np.c_[X.ravel(), Y.ravel(), np.full(X.size, lk["level"])]
    acc.add(V, F, M.WATER, mapping=MAP_XY)
