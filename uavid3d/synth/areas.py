"""Areas of the synthetic world: a content square with a street-grid frame and the occupancy
and ground-cover rasters that object placement fills, plus the footprint polygons it uses."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .presets import AreaSpec

__all__ = ["Area", "rect", "grid_point", "circle", "OCC_HARD", "OCC_SOFT", "OCC_BUILDING"]

OCC_HARD, OCC_SOFT, OCC_BUILDING = 1, 2, 4


@dataclass
class Area:
    spec: AreaSpec
    cx: float
    cy: float
    angle: float  # street grid orientation (radians, from +x)
    half: float  # half extent of the content square (axis aligned)
    res_occ: float = 0.5
    res_cover: float = 0.25
    occ: np.ndarray | None = None
    cover: np.ndarray | None = None
    forests: list = field(default_factory=list)  # (x, y, r)
    ao: np.ndarray | None = None  # ground ambient occlusion on the occupancy grid

    @property
    def x0(self):
        return self.cx - self.half

    @property
    def y0(self):
        return self.cy - self.half

    def contains(self, x, y, margin=0.0):
        return (np.abs(x - self.cx) <= self.half - margin) & (
            np.abs(y - self.cy) <= self.half - margin
        )

    def local(self, x, y):
        """Coordinates in the street-grid frame (u along the grid angle)."""
        dx, dy = x - self.cx, y - self.cy
        c, s = np.cos(self.angle), np.sin(self.angle)
        return c * dx + s * dy, -s * dx + c * dy

    def in_settlement(self, x, y):
        if self.spec.layout == "grid":
            u, v = self.local(x, y)
            S = self.spec.settlement_m
            return (np.abs(u) <= S) & (np.abs(v) <= S)
        return np.hypot(x - self.cx, y - self.cy) <= self.spec.settlement_m

    def _poly_px(self, poly, res):
        return np.round((np.asarray(poly) - [self.x0, self.y0]) / res * 16).astype(np.int32)

    def fill(self, raster_name, poly, value, *, bits=False):
        r = getattr(self, raster_name)
        res = self.res_occ if raster_name == "occ" else self.res_cover
        pts = self._poly_px(poly, res)
        if bits:
            # OR into a window around the polygon only (the rasters are large)
            lo = np.maximum(pts.min(0) // 16 - 1, 0)
            hi = np.minimum(pts.max(0) // 16 + 2, r.shape[::-1])
            if np.any(hi <= lo):
                return
            tmp = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), r.dtype)
            cv2.fillPoly(tmp, [pts - lo * 16], int(value), lineType=cv2.LINE_8, shift=4)
            np.bitwise_or(r[lo[1] : hi[1], lo[0] : hi[0]], tmp, out=r[lo[1] : hi[1], lo[0] : hi[0]])
        else:
            cv2.fillPoly(r, [pts], int(value), lineType=cv2.LINE_8, shift=4)

    def is_free(self, poly, bits=OCC_HARD | OCC_SOFT) -> bool:
        pts = np.asarray(poly)
        lo = np.floor((pts.min(0) - [self.x0, self.y0]) / self.res_occ).astype(int) - 1
        hi = np.ceil((pts.max(0) - [self.x0, self.y0]) / self.res_occ).astype(int) + 2
        n = self.occ.shape[0]
        if lo.min() < 0 or hi.max() > n:
            return False
        win = self.occ[lo[1] : hi[1], lo[0] : hi[0]]
        mask = np.zeros_like(win)
        p = np.round((pts - [self.x0, self.y0]) / self.res_occ * 16).astype(np.int32) - lo * 16
        cv2.fillConvexPoly(mask, p, 1, lineType=cv2.LINE_8, shift=4)
        return not np.any((win & bits)[mask > 0])

    def ao_at(self, x, y):
        gx = ((x - self.x0) / self.res_occ - 0.5).astype(np.float32)
        gy = ((y - self.y0) / self.res_occ - 0.5).astype(np.float32)
        N = len(gx)
        cols = 1024
        rows = -(-N // cols)
        pad = rows * cols - N
        gx = np.concatenate([gx, np.zeros(pad, np.float32)]).reshape(rows, cols)
        gy = np.concatenate([gy, np.zeros(pad, np.float32)]).reshape(rows, cols)
        r = cv2.remap(
            self.ao, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=1.0
        )
        return r.ravel()[:N]

    def cover_at(self, x, y):
        ix = np.floor((x - self.x0) / self.res_cover).astype(np.int64)
        iy = np.floor((y - self.y0) / self.res_cover).astype(np.int64)
        n = self.cover.shape[0]
        ok = (ix >= 0) & (iy >= 0) & (ix < n) & (iy < n)
        out = np.full(len(x), 255, np.uint8)
        out[ok] = self.cover[iy[ok], ix[ok]]
        return out


def rect(cx, cy, yaw, L, W):
    """Corners (4, 2) of an oriented rectangle, counter-clockwise."""
    d = np.array([np.cos(yaw), np.sin(yaw)])
    n = np.array([-d[1], d[0]])
    c = np.array([cx, cy])
    return np.array([c - d * L / 2 - n * W / 2, c + d * L / 2 - n * W / 2,
                     c + d * L / 2 + n * W / 2, c - d * L / 2 + n * W / 2])  # fmt: skip


def grid_point(ar: Area, u, v):
    """World (x, y) of street-grid coordinates (u, v) of ``ar``."""
    c, s = np.cos(ar.angle), np.sin(ar.angle)
    return (ar.cx + c * u - s * v, ar.cy + s * u + c * v)


def circle(x, y, r, n=24, rng=None, wobble=0.0):
    """Polygon (n, 2) of a circle, optionally wobbly (three lobes at a random phase)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rr = r * (1 + (wobble * np.sin(3 * a + (rng.uniform(0, 6) if rng is not None else 0))))
    return np.c_[x + rr * np.cos(a), y + rr * np.sin(a)]
