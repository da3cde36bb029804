"""Roads of the synthetic world: straight segments (carriageway half width, sidewalk, kind) laid
out per area (a street grid or winding roads), with a bin grid for nearest-segment queries."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .rng import stream

if TYPE_CHECKING:
    from .areas import Area

__all__ = ["Roads", "layout_roads", "ROAD_MAIN", "ROAD_STREET", "ROAD_COUNTRY", "ROAD_TRACK"]

ROAD_MAIN, ROAD_STREET, ROAD_COUNTRY, ROAD_TRACK = 0, 1, 2, 3


@dataclass
class Roads:
    """Straight road segments with a bin grid for fast nearest-segment queries."""

    A: np.ndarray  # (S, 2)
    B: np.ndarray  # (S, 2)
    hw: np.ndarray  # (S,) half width of the carriageway
    sidewalk: np.ndarray  # (S,) sidewalk width beyond it (0 = none)
    kind: np.ndarray  # (S,) ROAD_*
    bin_x0: float = 0.0
    bin_y0: float = 0.0
    bin_size: float = 20.0
    bins: np.ndarray | None = None  # (ny, nx, K) candidate segment ids, -1 = none

    @property
    def n(self):
        return len(self.A)

    def segment(self, s: int):
        """Start, length, unit direction, left normal and yaw of segment ``s``."""
        A, B = self.A[s], self.B[s]
        L = np.linalg.norm(B - A)
        d = (B - A) / L
        return A, L, d, np.array([-d[1], d[0]]), np.arctan2(d[1], d[0])

    def build_bins(self, extent, size=20.0):
        ab = self.B - self.A
        self.Ax = np.ascontiguousarray(self.A[:, 0])
        self.Ay = np.ascontiguousarray(self.A[:, 1])
        self.reach = self.hw + self.sidewalk
        self.L = np.linalg.norm(ab, axis=1)
        self.ux = ab[:, 0] / np.maximum(self.L, 1e-9)
        self.uy = ab[:, 1] / np.maximum(self.L, 1e-9)
        x0, y0, x1, y1 = extent
        nx = int(np.ceil((x1 - x0) / size)) + 1
        ny = int(np.ceil((y1 - y0) / size)) + 1
        self.bin_x0, self.bin_y0, self.bin_size = x0, y0, size
        lists = [[] for _ in range(nx * ny)]
        cx = x0 + (np.arange(nx) + 0.5) * size
        cy = y0 + (np.arange(ny) + 0.5) * size
        CX, CY = np.meshgrid(cx, cy)
        for s in range(self.n):
            reach = self.hw[s] + self.sidewalk[s] + 0.75 * size
            lo = np.minimum(self.A[s], self.B[s]) - reach
            hi = np.maximum(self.A[s], self.B[s]) + reach
            i0, i1 = max(int((lo[0] - x0) // size), 0), min(int((hi[0] - x0) // size) + 1, nx)
            j0, j1 = max(int((lo[1] - y0) // size), 0), min(int((hi[1] - y0) // size) + 1, ny)
            if i0 >= i1 or j0 >= j1:
                continue
            px, py = CX[j0:j1, i0:i1].ravel(), CY[j0:j1, i0:i1].ravel()
            d, _, _ = _seg_dist(px, py, self.A[s], self.B[s])
            jj, ii = np.divmod(np.flatnonzero(d < reach), i1 - i0)
            for j, i in zip(jj + j0, ii + i0, strict=True):
                lists[j * nx + i].append(s)
        K = max(1, max((len(v) for v in lists), default=1))
        bins = np.full((ny * nx, K), -1, np.int32)
        for k, v in enumerate(lists):
            bins[k, : len(v)] = v
        self.bins = bins.reshape(ny, nx, K)

    def query(self, x, y):
        """Nearest segment within its reach: (seg id or -1, signed across distance, along
        distance, half width, sidewalk width, kind)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        n = len(x)
        seg = np.full(n, -1, np.int64)
        across = np.zeros(n)
        along = np.zeros(n)
        if self.n == 0 or n == 0:
            return seg, across, along, np.zeros(n), np.zeros(n), np.zeros(n, np.int64)
        ny, nx, K = self.bins.shape
        inv = 1.0 / self.bin_size
        i = np.clip(((x - self.bin_x0) * inv).astype(np.int64), 0, nx - 1)  # >= 0: trunc = floor
        j = np.clip(((y - self.bin_y0) * inv).astype(np.int64), 0, ny - 1)
        cand = self.bins[j, i]  # (n, K)
        best = np.full(n, np.inf)
        for k in range(K):
            ck = cand[:, k]
            if k == 0:  # most points: no compaction, no scatter
                q = None
                s = np.maximum(ck, 0)
                xs, ys = x, y
            else:
                q = np.flatnonzero(ck >= 0)  # compact: few bins hold more than one segment
                if len(q) == 0:
                    break
                s = ck[q]
                xs, ys = x[q], y[q]
            ux, uy, L = self.ux[s], self.uy[s], self.L[s]
            dx = xs - self.Ax[s]
            dy = ys - self.Ay[s]
            t = dx * ux + dy * uy
            tc = np.clip(t, 0, L)
            d = np.hypot(dx - tc * ux, dy - tc * uy)
            # distance beyond the road's outer edge, so a wide road wins near a junction
            score = d - self.reach[s]
            if q is None:
                ok = ck >= 0
                best = np.where(ok, score, np.inf)
                seg = np.where(ok, ck, -1).astype(np.int64)
                across = np.where(ux * dy - uy * dx >= 0, d, -d)
                along = t
                continue
            upd = score < best[q]
            qu = q[upd]
            best[qu] = score[upd]
            seg[qu] = s[upd]
            across[qu] = np.where(ux * dy - uy * dx >= 0, d, -d)[upd]
            along[qu] = t[upd]
        hit = seg >= 0
        sg = np.where(hit, seg, 0)
        return (seg, across, along, np.where(hit, self.hw[sg], 0.0),
                np.where(hit, self.sidewalk[sg], 0.0), np.where(hit, self.kind[sg], 0))  # fmt: skip

    def min_clearance(self, x, y):
        """Distance from points to the nearest road edge incl. sidewalk (negative inside)."""
        seg, across, *_ = self.query(x, y)
        out = np.full(len(np.atleast_1d(x)), np.inf)
        hit = seg >= 0
        s = seg[hit]
        out[hit] = np.abs(across[hit]) - self.hw[s] - self.sidewalk[s]
        return out


def _seg_dist(px, py, A, B):
    """Distance of points to segments (broadcast), along-coordinate from A, side sign."""
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    ab = B - A
    L = np.linalg.norm(ab, axis=-1)
    u = ab / np.maximum(L, 1e-9)[..., None]
    dx = px - A[..., 0]
    dy = py - A[..., 1]
    t = dx * u[..., 0] + dy * u[..., 1]
    tc = np.clip(t, 0, L)
    qx = dx - tc * u[..., 0]
    qy = dy - tc * u[..., 1]
    cross = u[..., 0] * dy - u[..., 1] * dx
    return np.hypot(qx, qy), t, np.where(cross >= 0, 1.0, -1.0)


def layout_roads(areas, seed: int) -> Roads:
    """The road segments of every area (one "roads" stream per area)."""
    segs = []  # (ax, ay, bx, by, hw, sidewalk, kind)
    for ar in areas:
        rng = stream(seed, "roads", ar.spec.name)
        lay = ar.spec.layout
        if lay in ("grid", "rural"):
            segs += _grid_roads(ar, rng, rural=(lay == "rural"))
        else:
            segs += _winding_roads(ar, rng, wild=(lay == "wild"))
    a = np.array(segs, float).reshape(-1, 7)
    return Roads(a[:, 0:2].copy(), a[:, 2:4].copy(), a[:, 4].copy(), a[:, 5].copy(),
                 a[:, 6].astype(np.int64))  # fmt: skip


def _grid_roads(ar: Area, rng, rural: bool):
    S = ar.spec.settlement_m
    blk = ar.spec.block_m
    c, s = np.cos(ar.angle), np.sin(ar.angle)

    def w(u, v):
        return (ar.cx + c * u - s * v, ar.cy + s * u + c * v)

    def lines(spacing):
        n = max(1, int(2 * S / spacing))
        pos = (np.arange(n + 1) - n / 2) * (2 * S / n)
        return pos + rng.uniform(-0.12, 0.12, len(pos)) * spacing

    us = lines(blk * (1.6 if rural else 1.0))
    vs = lines(blk * (2.0 if rural else 1.25))
    main_u = int(np.argmin(np.abs(us)))
    out = []
    far = ar.half + 400.0
    street_hw, walk = (2.6, 0.0) if rural else (3.0, 1.8)
    for k, u in enumerate(us):
        if k == main_u:
            out.append(
                (
                    *w(u, -far),
                    *w(u, far),
                    3.6 if rural else 4.0,
                    0.0 if rural else 2.5,
                    ROAD_MAIN,
                )
            )
            continue
        cuts = np.r_[-S, vs[(vs > -S) & (vs < S)], S]
        for v0, v1 in zip(cuts[:-1], cuts[1:], strict=True):
            if rng.random() < (0.25 if rural else 0.1):
                continue
            kind = ROAD_TRACK if (rural and rng.random() < 0.4) else ROAD_STREET
            out.append((*w(u, v0), *w(u, v1), 1.8 if kind == ROAD_TRACK else street_hw,
                        0.0 if kind == ROAD_TRACK else walk, kind))  # fmt: skip
    for v in vs:
        cuts = np.r_[-S, us[(us > -S) & (us < S)], S]
        for u0, u1 in zip(cuts[:-1], cuts[1:], strict=True):
            if rng.random() < (0.3 if rural else 0.12):
                continue
            out.append((*w(u0, v), *w(u1, v), street_hw, walk, ROAD_STREET))
    # country roads leaving the settlement
    for v in rng.choice(vs, size=min(2, len(vs)), replace=False):
        out.append((*w(S, v), *w(far, v), 2.75, 0.0, ROAD_COUNTRY))
        out.append((*w(-far, v), *w(-S, v), 2.75, 0.0, ROAD_TRACK if rural else ROAD_COUNTRY))
    return out


def _winding_roads(ar: Area, rng, wild: bool):
    out = []
    n_roads = 2 if wild else 4
    start = rng.uniform(0, 2 * np.pi)
    far = ar.half + 300.0
    for k in range(n_roads):
        a0 = start + k * 2 * np.pi / n_roads + rng.uniform(-0.3, 0.3)
        p = np.array([ar.cx + far * np.cos(a0), ar.cy + far * np.sin(a0)])
        head = a0 + np.pi + rng.uniform(-0.25, 0.25)
        main = (k == 0) and not wild
        hw, kind = (
            (3.25, ROAD_MAIN) if main else ((1.7, ROAD_TRACK) if wild else (2.7, ROAD_STREET))
        )
        travelled = 0.0
        while travelled < 2 * far:
            step = 18.0
            # steer gently back toward the centre, then wander
            to_c = np.arctan2(ar.cy - p[1], ar.cx - p[0])
            err = np.angle(np.exp(1j * (to_c - head)))
            head += 0.08 * err * (travelled < far) + rng.normal(0, 0.07)
            q = p + step * np.array([np.cos(head), np.sin(head)])
            out.append((*p, *q, hw, 0.0, kind))
            p = q
            travelled += step
    return out
