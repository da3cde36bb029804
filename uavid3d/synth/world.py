"""The synthetic world: georeferenced terrain, roads, buildings, trees, vehicles, a lake, ground
cover and GCP targets, in two epochs (``video`` and the older ``lidar``), as triangle meshes in
open3d ``RaycastingScene`` s. Conventions: ``docs/conventions.md``.

World frame: projected CRS coordinates (``geo.crs``) minus ``global_shift`` (x, y rounded to
100 m; z not shifted), z up, heights orthometric in ``geo.vertical_datum``.

Ground truth accessors:

* :meth:`World.surface_height` - exact height of the terrain mesh (DTM) at (x, y);
* :meth:`World.raycast` / :meth:`World.dsm_height` - hits on the full scene of an epoch;
* :meth:`World.to_lonlat` / :meth:`World.from_lonlat` / :meth:`World.to_projected`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from . import materials as M
from .flight import plan_horizontal, view_reach
from .meshes import (
    MAP_FRAME,
    MAP_TRIPLANAR,
    MAP_XY,
    MeshAccumulator,
    MeshArrays,
    box_quads,
    cone,
    frames_for_quads,
    prism,
    quads,
    unit_icosphere,
    vertex_normals,  # fmt: skip
)
from .presets import AreaSpec, Preset
from .rng import stream
from .textures import PALETTE, hash01, srgb_to_linear

__all__ = ["World", "build_world", "Area", "Roads"]

ROAD_MAIN, ROAD_STREET, ROAD_COUNTRY, ROAD_TRACK = 0, 1, 2, 3
OCC_HARD, OCC_SOFT, OCC_BUILDING = 1, 2, 4


# -- terrain -----------------------------------------------------------------------------------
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


# -- roads -------------------------------------------------------------------------------------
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


# -- areas -------------------------------------------------------------------------------------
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


# -- the world ---------------------------------------------------------------------------------
@dataclass
class World:
    preset: Preset
    seed: int
    global_shift: tuple[float, float, float]
    heightfield: HeightField
    terrain: Terrain
    roads: Roads
    areas: list[Area]
    plans: dict  # sequence name -> horizontal plan (see flight.plan_horizontal)
    acc: MeshAccumulator
    part_color: np.ndarray  # (P, 3) linear RGB
    part_param: np.ndarray  # (P, 4)
    objects: list[dict]
    lakes: list[dict]
    field_frame: dict
    gcps: list[dict] = field(default_factory=list)
    _meshes: dict = field(default_factory=dict)
    _scenes: dict = field(default_factory=dict)
    _transformers: dict = field(default_factory=dict)

    # -- georeferencing ----------------------------------------------------------------------
    @property
    def crs(self) -> str:
        return self.preset.geo.crs

    def _tf(self, src, dst):
        key = (src, dst)
        if key not in self._transformers:
            from pyproj import Transformer

            self._transformers[key] = Transformer.from_crs(src, dst, always_xy=True)
        return self._transformers[key]

    def to_projected(self, x, y):
        return np.asarray(x) + self.global_shift[0], np.asarray(y) + self.global_shift[1]

    def to_lonlat(self, x, y):
        E, N = self.to_projected(x, y)
        return self._tf(self.crs, "EPSG:4326").transform(E, N)

    def from_lonlat(self, lon, lat):
        E, N = self._tf("EPSG:4326", self.crs).transform(lon, lat)
        return np.asarray(E) - self.global_shift[0], np.asarray(N) - self.global_shift[1]

    # -- geometry ----------------------------------------------------------------------------
    def surface_height(self, x, y) -> np.ndarray:
        """Exact terrain (DTM, bare ground) height at world (x, y); NaN outside the grid."""
        return self.terrain.height(x, y)

    def mesh(self, epoch: str = "video", *, vegetation: bool = True) -> MeshArrays:
        key = (epoch, vegetation)
        if key not in self._meshes:
            excl = () if vegetation else M.VEGETATION
            self._meshes[key] = self.acc.build(epoch, exclude_mats=excl)
        return self._meshes[key]

    def scene(self, epoch: str = "video", *, vegetation: bool = True):
        import open3d as o3d

        key = (epoch, vegetation)
        if key not in self._scenes:
            m = self.mesh(epoch, vegetation=vegetation)
            sc = o3d.t.geometry.RaycastingScene()
            sc.add_triangles(o3d.core.Tensor(m.V.astype(np.float32)),
                             o3d.core.Tensor(m.F.astype(np.uint32)))  # fmt: skip
            self._scenes[key] = sc
        return self._scenes[key]

    def raycast(self, origins, dirs, epoch: str = "video", *, vegetation: bool = True):
        """Cast rays (N, 3) + (N, 3); returns t (inf = miss), triangle id (-1), barycentric
        (N, 2) and the flat normal (N, 3). Directions need not be unit: ``t`` is in units of
        the direction's length."""
        import open3d as o3d

        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        out = self.scene(epoch, vegetation=vegetation).cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy().astype(np.int64)
        prim[~np.isfinite(t)] = -1
        return t, prim, out["primitive_uvs"].numpy(), out["primitive_normals"].numpy()

    def occluded(self, origins, dirs, tfar=np.inf, epoch="video") -> np.ndarray:
        import open3d as o3d

        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        return (
            self.scene(epoch)
            .test_occlusions(o3d.core.Tensor.from_numpy(rays), tfar=float(tfar))
            .numpy()
            .astype(bool)
        )

    def dsm_height(self, x, y, epoch: str = "video"):
        """Height of the first surface seen from straight above (roofs, canopy, water) and its
        material."""
        x = np.asarray(x, dtype=np.float64).ravel()
        y = np.asarray(y, dtype=np.float64).ravel()
        top = float(np.nanmax(self.terrain.H)) + 500.0
        o = np.c_[x, y, np.full(len(x), top)]
        d = np.tile([0.0, 0.0, -1.0], (len(x), 1))
        t, prim, _, _ = self.raycast(o, d, epoch)
        mat = np.where(prim >= 0, self.mesh(epoch).mat[np.maximum(prim, 0)], M.SKY)
        return top - t.astype(np.float64), mat

    # -- ground cover ------------------------------------------------------------------------
    def classify_ground(self, x, y, z=None):
        """Ground material of terrain points plus the per-point frames the textures need."""
        n = len(x)
        mat = np.zeros(n, np.uint8)
        seg, across, along, hw, sw, kind = self.roads.query(x, y)
        aa = np.abs(across)
        on_road = (seg >= 0) & (aa <= hw)
        on_walk = (seg >= 0) & ~on_road & (aa <= hw + sw)
        mat[on_road] = np.where(kind[on_road] == ROAD_TRACK, M.TRACK, M.ASPHALT)
        mat[on_walk] = M.SIDEWALK
        # the cover rasters of the areas (code 0 = the area's default), else fields
        lot_u = np.zeros(n)
        lot_v = np.zeros(n)
        lot_angle = np.zeros(n)
        for ar in self.areas:
            s = np.flatnonzero(ar.contains(x, y))
            if len(s) == 0:
                continue
            u, v = ar.local(x[s], y[s])
            lot_u[s], lot_v[s] = u, v
            lot_angle[s] = ar.angle
            dflt = M.MEADOW if ar.spec.default_cover == "meadow" else M.FIELD
            free = mat[s] == 0
            c = ar.cover_at(x[s], y[s])
            c = np.where((c == 0) | (c == 255), dflt, c)
            mat[s] = np.where(free, c, mat[s])
        mat[mat == 0] = M.FIELD
        # shore: sand/mud where the terrain is just above a lake
        if z is not None:
            for lk in self.lakes:
                near = (mat != M.ASPHALT) & (z < lk["level"] + 0.45)
                near &= np.hypot(x - lk["cx"], y - lk["cy"]) < 1.6 * lk["R"]
                mat[near] = M.SAND
        gcp_q = np.zeros(n)
        for g in self.gcps:
            dx, dy = x - g["x"], y - g["y"]
            c, s_ = np.cos(g["angle"]), np.sin(g["angle"])
            a, b = c * dx + s_ * dy, -s_ * dx + c * dy
            h2 = g["size"] / 2
            inside = (np.abs(a) <= h2) & (np.abs(b) <= h2)
            if np.any(inside):
                mat[inside] = M.GCP_TARGET
                gcp_q[inside] = ((a[inside] >= 0) == (b[inside] >= 0)).astype(float)
        # field parcels: analytic, so their edges are sharp at any resolution
        crop = np.zeros(n, np.int64)
        row_t = np.zeros(n)
        row_period = np.ones(n)
        fs = np.flatnonzero(mat == M.FIELD)
        if len(fs):
            ff = self.field_frame
            ca, sa = np.cos(ff["angle"]), np.sin(ff["angle"])
            fu = ca * x[fs] + sa * y[fs]
            fv = -sa * x[fs] + ca * y[fs]
            iu = np.floor(fu / ff["lu"])
            iv = np.floor((fv + hash01(iu, 0, 21) * ff["lv"]) / ff["lv"])
            crop[fs] = np.minimum((hash01(iu, iv, 22) * 6).astype(np.int64), 5)
            row_t[fs] = np.where(hash01(iu, iv, 23) > 0.5, fu, fv)
            row_period[fs] = 0.45 + 0.35 * hash01(iu, iv, 24)
        off = seg < 0
        road = {"across": np.where(off, lot_v, across), "along": np.where(off, lot_u, along),
                "hw": hw, "sw": sw,
                "marked": np.isin(kind, (ROAD_MAIN, ROAD_COUNTRY)).astype(np.float32)}  # fmt: skip
        parcel = {"crop": crop, "row_t": row_t, "row_period": row_period, "lot_u": lot_u,
                  "lot_v": lot_v, "lot_angle": lot_angle, "gcp_q": gcp_q}  # fmt: skip
        return mat, road, parcel

    def ground_ao(self, x, y):
        """Ambient occlusion (0..1) of ground points next to buildings and hedges."""
        ao = np.ones(len(x), np.float32)
        for ar in self.areas:
            inside = ar.contains(x, y)
            if np.any(inside):
                s = np.flatnonzero(inside)
                ao[s] = ar.ao_at(x[s], y[s])
        return ao

    # -- bookkeeping -------------------------------------------------------------------------
    def area(self, name: str) -> Area:
        for a in self.areas:
            if a.spec.name == name:
                return a
        raise KeyError(name)

    def epoch_changes(self) -> list[dict]:
        return [
            {k: o[k] for k in ("id", "kind", "change", "epochs", "bbox")}
            for o in self.objects
            if o["change"] != "none"
        ]

    def describe(self) -> dict:
        x0, y0, x1, y1 = self.terrain.extent
        return {
            "terrain": {"extent": [x0, y0, x1, y1], "grid_m": self.terrain.step,
                        "n_triangles": int(2 * (self.terrain.nx - 1) * (self.terrain.ny - 1))},
            "areas": [{"name": a.spec.name, "center": [a.cx, a.cy], "half_size_m": a.half,
                       "grid_angle_deg": float(np.degrees(a.angle)),
                       "forests": [list(map(float, f)) for f in a.forests]} for a in self.areas],
            "roads": {"n_segments": int(self.roads.n)},
            "lakes": [{k: (float(v) if np.isscalar(v) else np.asarray(v).tolist()) for k, v in lk.items()}
                      for lk in self.lakes],
            "objects": {k: sum(1 for o in self.objects if o["kind"] == k)
                        for k in sorted({o["kind"] for o in self.objects})},
            "mesh_triangles": {"video": int(self.mesh("video").n_triangles),
                               "lidar": int(self.mesh("lidar").n_triangles)},
            "field_frame": {k: float(v) for k, v in self.field_frame.items()},
        }  # fmt: skip


# -- building the world ------------------------------------------------------------------------
def _global_shift(preset: Preset):
    from pyproj import Transformer

    tf = Transformer.from_crs("EPSG:4326", preset.geo.crs, always_xy=True)
    E, N = tf.transform(preset.geo.lon, preset.geo.lat)
    return (float(np.round(E, -2)), float(np.round(N, -2)), 0.0), (E, N)


def build_world(preset: Preset, seed: int = 0) -> World:
    """Everything but the GCP targets (those need the camera poses: :func:`place_gcps`)."""
    shift, (E, N) = _global_shift(preset)
    ca = (E - shift[0], N - shift[1])
    rng = stream(seed, "layout")
    # areas and their street-grid angles
    areas = []
    for spec in preset.areas:
        ang = float(rng.uniform(0, np.pi / 2))
        areas.append(
            Area(spec, ca[0] + spec.offset_m[0], ca[1] + spec.offset_m[1], ang, spec.half_size_m)
        )
    # horizontal flight plans decide how far the content must reach
    plans = {}
    for s in preset.sequences:
        ar = next(a for a in areas if a.spec.name == s.area)
        plans[s.name] = plan_horizontal(s, (ar.cx, ar.cy), ar.angle, stream(seed, "flight", s.name))
        reach = view_reach(s, preset.camera)
        xy = plans[s.name]["xy"]
        need = np.max(np.abs(xy - [ar.cx, ar.cy])) + reach
        ar.half = float(max(ar.half, need))
    # terrain
    t = preset.terrain
    trng = stream(seed, "terrain")
    modes = []
    for w, lf in ((1.0, 1.0), (0.55, 0.63), (0.4, 1.5), (0.25, 0.41)):
        modes.append(
            (
                t.hill_amplitude_m * w,
                t.hill_wavelength_m * lf,
                trng.uniform(0, np.pi),
                trng.uniform(0, 2 * np.pi),
            )
        )
    for _ in range(6):
        modes.append(
            (
                t.roughness_m * trng.uniform(0.5, 1.0),
                trng.uniform(40, 120),
                trng.uniform(0, np.pi),
                trng.uniform(0, 2 * np.pi),
            )
        )
    hf = HeightField(t.base_height_m, np.array(modes))
    lakes = []
    for ar in areas:
        if ar.spec.lake:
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
            lakes.append(lk)
    margin = 150.0 + preset.gdem.margin_m
    x0 = min(a.cx - a.half for a in areas) - margin
    y0 = min(a.cy - a.half for a in areas) - margin
    x1 = max(a.cx + a.half for a in areas) + margin
    y1 = max(a.cy + a.half for a in areas) + margin
    step = t.grid_m
    nx = int(np.ceil((x1 - x0) / step)) + 1
    ny = int(np.ceil((y1 - y0) / step)) + 1
    X, Y = np.meshgrid(x0 + step * np.arange(nx), y0 + step * np.arange(ny))
    terrain = Terrain(x0, y0, step, hf(X, Y))

    acc = MeshAccumulator()
    V, F, VN = terrain.mesh()
    acc.add(V, F, M.TERRAIN, mapping=MAP_XY, VN=VN)
    for lk in lakes:
        _add_lake(acc, hf, terrain, lk)

    builder = _Builder(preset, seed, terrain, acc)
    roads = builder.roads(areas)
    roads.build_bins(terrain.extent)
    builder.road_obj = roads
    for ar in areas:
        paths = [plans[s.name]["xy"] for s in preset.sequences if s.area == ar.spec.name]
        builder.populate(ar, roads, lakes, np.concatenate(paths) if paths else np.zeros((0, 2)))
    ff_rng = stream(seed, "fields")
    field_frame = {"angle": float(areas[0].angle + ff_rng.uniform(-0.3, 0.3)),
                   "lu": float(ff_rng.uniform(90, 160)), "lv": float(ff_rng.uniform(28, 60))}  # fmt: skip
    return World(preset, seed, shift, hf, terrain, roads, areas, plans, acc,
                 np.array(builder.colors, np.float32).reshape(-1, 3),
                 np.array(builder.params, np.float32).reshape(-1, 4), builder.objects, lakes,
                 field_frame)  # fmt: skip


def _add_lake(acc, hf, terrain, lk):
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


class _Builder:
    """Places roads and objects of the areas and adds their meshes."""

    def __init__(self, preset: Preset, seed: int, terrain: Terrain, acc: MeshAccumulator):
        self.p = preset
        self.seed = seed
        self.terrain = terrain
        self.acc = acc
        self.colors: list = []
        self.params: list = []
        self.objects: list[dict] = []
        self.road_obj: Roads | None = None

    # -- parts and objects -------------------------------------------------------------------
    def part(self, color, param=(0, 0, 0, 0)) -> int:
        self.colors.append(list(srgb_to_linear(color)))
        self.params.append(list(param))
        return len(self.colors) - 1

    def obj(self, kind, epochs, change, bbox):
        oid = len(self.objects)
        self.objects.append({"id": oid, "kind": kind, "epochs": sorted(epochs), "change": change,
                             "bbox": [float(v) for v in bbox]})  # fmt: skip
        return oid

    def h(self, x, y):
        return self.terrain.height(np.asarray(x, float), np.asarray(y, float))

    # -- roads -------------------------------------------------------------------------------
    def roads(self, areas) -> Roads:
        segs = []  # (ax, ay, bx, by, hw, sidewalk, kind)
        for ar in areas:
            rng = stream(self.seed, "roads", ar.spec.name)
            lay = ar.spec.layout
            if lay in ("grid", "rural"):
                segs += self._grid_roads(ar, rng, rural=(lay == "rural"))
            else:
                segs += self._winding_roads(ar, rng, wild=(lay == "wild"))
        a = np.array(segs, float).reshape(-1, 7)
        return Roads(a[:, 0:2].copy(), a[:, 2:4].copy(), a[:, 4].copy(), a[:, 5].copy(),
                     a[:, 6].astype(np.int64))  # fmt: skip

    def _grid_roads(self, ar: Area, rng, rural: bool):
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

    def _winding_roads(self, ar: Area, rng, wild: bool):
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

    # -- population --------------------------------------------------------------------------
    def populate(self, ar: Area, roads: Roads, lakes, paths=None):
        spec = ar.spec
        n_occ = int(np.ceil(2 * ar.half / ar.res_occ))
        n_cov = int(np.ceil(2 * ar.half / ar.res_cover))
        ar.occ = np.zeros((n_occ, n_occ), np.uint8)
        ar.cover = np.zeros((n_cov, n_cov), np.uint8)
        rng = stream(self.seed, "populate", spec.name)
        # roads are hard obstacles; the settlement is lawn
        for s in range(roads.n):
            A, B = roads.A[s], roads.B[s]
            L = np.linalg.norm(B - A)
            mid = (A + B) / 2
            yaw = np.arctan2(*(B - A)[::-1])
            ar.fill(
                "occ",
                rect(*mid, yaw, L + 2 * roads.hw[s], 2 * (roads.hw[s] + roads.sidewalk[s]) + 1.0),
                OCC_HARD,
                bits=True,
            )
        if lakes:
            # the water and its shore are hard obstacles (from the terrain, not a circle)
            g = ar.x0 + (np.arange(n_occ) + 0.5) * ar.res_occ
            gy = ar.y0 + (np.arange(n_occ) + 0.5) * ar.res_occ
            GX, GY = np.meshgrid(g, gy)
            hz = self.terrain.height(GX, GY)
            for lk in lakes:
                wet = (hz < lk["level"] + 0.8) & (
                    np.hypot(GX - lk["cx"], GY - lk["cy"]) < 1.6 * lk["R"]
                )
                ar.occ[wet] |= OCC_HARD
        if spec.layout == "grid":
            S = spec.settlement_m + 12.0
            ar.fill(
                "cover", [_rot(ar, u, v) for u, v in ((-S, -S), (S, -S), (S, S), (-S, S))], M.LAWN
            )
        elif spec.layout != "wild":
            for s in range(roads.n):
                A, B = roads.A[s], roads.B[s]
                mid = (A + B) / 2
                if np.hypot(mid[0] - ar.cx, mid[1] - ar.cy) > spec.settlement_m:
                    continue
                yaw = np.arctan2(*(B - A)[::-1])
                ar.fill("cover", rect(*mid, yaw, np.linalg.norm(B - A) + 10, 70.0), M.LAWN)
        # forests first (outside the settlement), so houses do not land in them
        for k in range(spec.forest_patches):
            r = spec.forest_radius_m * rng.uniform(0.7, 1.3)
            for _ in range(30):
                # forests where the flights look (the inner part of the area) or further out,
                # not in the settlement (except in the wild) and not over a lake
                rr = 0.55 if k % 2 == 0 else 0.85
                fx, fy = (
                    ar.cx + rng.uniform(-rr, rr) * ar.half,
                    ar.cy + rng.uniform(-rr, rr) * ar.half,
                )
                wet = any(
                    np.hypot(fx - lk["cx"], fy - lk["cy"]) < 0.9 * lk["R"] + r for lk in lakes
                )
                settled = (
                    ar.in_settlement(np.array([fx]), np.array([fy]))[0] and spec.layout != "wild"
                )
                # the drone flies low: no forest right under a flight path
                under = paths is not None and len(paths) > 0
                under = under and np.min(np.hypot(paths[:, 0] - fx, paths[:, 1] - fy)) < r + 30
                if not wet and not settled and not under:
                    break
            ar.forests.append((float(fx), float(fy), float(r)))
            ar.fill("cover", _circle(fx, fy, r + 3, 40, rng, 0.12), M.FOREST_FLOOR)
        if spec.layout in ("grid", "rural", "village", "wild"):
            self._houses(ar, roads, rng)
        self._trees(ar, roads, rng, lakes)
        self._vehicles(ar, roads)
        # ambient occlusion of the ground around buildings and hedges (contact shadows)
        foot = ((ar.occ & OCC_BUILDING) > 0).astype(np.float32)
        blur = cv2.GaussianBlur(foot, (0, 0), 1.6 / ar.res_occ)
        ar.ao = (1.0 - 0.5 * np.clip(blur * 1.6, 0, 1)).astype(np.float32)

    # -- houses ------------------------------------------------------------------------------
    def _houses(self, ar: Area, roads: Roads, rng):
        spec = ar.spec
        lid = self.p.lidar
        placed = []
        for s in range(roads.n):
            if roads.kind[s] == ROAD_COUNTRY:
                continue
            if roads.kind[s] == ROAD_TRACK and spec.layout != "wild":
                continue
            A, L, d, nrm, yaw = roads.segment(s)
            t = rng.uniform(3, 10)
            while t < L - 4:
                base = A + d * t
                for side in (-1, 1):
                    if not ar.in_settlement(np.array([base[0]]), np.array([base[1]]))[0]:
                        continue
                    if rng.random() > spec.house_prob:
                        continue
                    large = rng.random() < spec.large_building_prob
                    if large:
                        W, D = rng.uniform(24, 44), rng.uniform(12, 16)
                        setback = rng.uniform(8, 13)
                    else:
                        W, D = rng.uniform(8, 12), rng.uniform(9, 13)
                        setback = rng.uniform(3, 7)
                    off = roads.hw[s] + roads.sidewalk[s] + setback + D / 2
                    c = base + side * nrm * off
                    foot = rect(*c, yaw, W + 3.0, D + 3.0)
                    if not ar.is_free(foot):
                        continue
                    ar.fill("occ", rect(*c, yaw, W + 1.0, D + 1.0), OCC_HARD, bits=True)
                    ar.fill("occ", rect(*c, yaw, W, D), OCC_BUILDING, bits=True)
                    placed.append((c, yaw, W, D, large, side, nrm, s, off))
                t += rng.uniform(14, 20) if spec.layout == "grid" else rng.uniform(18, 30)
        n = len(placed)
        new = rng.random(n) < lid.new_building_frac
        for k, (c, yaw, W, D, large, side, nrm, s, off) in enumerate(placed):
            epochs = ("video",) if new[k] else ("video", "lidar")
            change = "new" if new[k] else "none"
            self._house(ar, rng, c, yaw, W, D, large, epochs, change)
            # driveway / parking and a garden
            front = c - side * nrm * (D / 2)
            edge = c - side * nrm * (off - roads.hw[s])
            mid = (front + edge) / 2
            dl = np.linalg.norm(front - edge)
            if large:
                ar.fill("cover", rect(*(mid + 0.0), yaw, W, dl), M.PARKING)
                ar.fill("occ", rect(*mid, yaw, W, dl), OCC_SOFT, bits=True)
                self._park_lot(ar, rng, mid, yaw, W, dl)
            else:
                sh = rng.uniform(-0.3, 0.3) * W
                dm = mid + np.array([np.cos(yaw), np.sin(yaw)]) * sh
                ar.fill("cover", rect(*dm, yaw + np.pi / 2, dl, 3.2), M.PAVEMENT)
                ar.fill("occ", rect(*dm, yaw + np.pi / 2, dl, 3.2), OCC_SOFT, bits=True)
                if rng.random() < 0.4 and dl > 6:
                    self._car(rng, dm, yaw + np.pi / 2, ("video",), "moved")
                dvec = np.array([np.cos(yaw), np.sin(yaw)])
                if rng.random() < 0.7:  # patio behind the house and a path into the garden
                    pd = rng.uniform(2.5, 4.0)
                    pw = rng.uniform(3.0, 0.7 * W)
                    pc = c + side * nrm * (D / 2 + pd / 2) + dvec * rng.uniform(-0.2, 0.2) * W
                    ar.fill(
                        "cover",
                        rect(*pc, yaw, pw, pd),
                        M.PAVEMENT if rng.random() < 0.7 else M.GRAVEL,
                    )
                    if rng.random() < 0.5:
                        pl = rng.uniform(5, 12)
                        ar.fill(
                            "cover",
                            rect(*(pc + side * nrm * (pd / 2 + pl / 2)), yaw + np.pi / 2, pl, 0.9),
                            M.PAVEMENT,
                        )
                for _ in range(rng.poisson(1.2)):  # flower and vegetable beds
                    bc = (
                        c
                        + side * nrm * (D / 2 + rng.uniform(3, 12))
                        + dvec * rng.uniform(-0.6, 0.6) * W
                    )
                    ar.fill(
                        "cover",
                        rect(
                            *bc,
                            yaw + rng.choice([0, np.pi / 2]),
                            rng.uniform(2, 7),
                            rng.uniform(0.8, 2.5),
                        ),
                        M.SOIL,
                    )
                if rng.random() < 0.35:  # front hedge along the street
                    hc = (
                        c
                        - side * nrm * (off - roads.hw[s] - roads.sidewalk[s] - 0.9)
                        + dvec * (W / 4 + 2)
                    )
                    self._hedge(ar, rng, hc, yaw, W / 2 + 1.5)
                if rng.random() < 0.3:
                    sp = (
                        c
                        + side * nrm * (D / 2 + rng.uniform(6, 10))
                        + np.array([np.cos(yaw), np.sin(yaw)]) * rng.uniform(-3, 3)
                    )
                    foot = rect(*sp, yaw, 3.2, 2.6)
                    if ar.is_free(foot):
                        ar.fill("occ", foot, OCC_HARD, bits=True)
                        ar.fill("occ", rect(*sp, yaw, 3.0, 2.4), OCC_BUILDING, bits=True)
                        self._shed(rng, sp, yaw, ("video", "lidar"))
                if rng.random() < 0.4:  # hedge on a lot boundary
                    hp = c + side * nrm * (D / 2 + 6) + dvec * (W / 2 + 3.5) * rng.choice([-1, 1])
                    self._hedge(ar, rng, hp, yaw + np.pi / 2, rng.uniform(8, 16))
        # buildings that stood in the LiDAR epoch and are gone in the video
        n_removed = int(round(lid.removed_building_frac * n))
        tries = 0
        while n_removed > 0 and tries < 200:
            tries += 1
            s = int(rng.integers(roads.n))
            if roads.kind[s] in (ROAD_COUNTRY, ROAD_TRACK):
                continue
            A, L, d, nrm, _ = roads.segment(s)
            base = A + d * rng.uniform(5, max(L - 5, 6))
            if not ar.in_settlement(np.array([base[0]]), np.array([base[1]]))[0]:
                continue
            W, D = rng.uniform(8, 12), rng.uniform(9, 13)
            c = base + rng.choice([-1, 1]) * nrm * (roads.hw[s] + roads.sidewalk[s] + 6 + D / 2)
            foot = rect(*c, np.arctan2(d[1], d[0]), W + 3, D + 3)
            if not ar.is_free(foot):
                continue
            ar.fill("occ", foot, OCC_HARD, bits=True)
            self._house(ar, rng, c, np.arctan2(d[1], d[0]), W, D, False, ("lidar",), "removed")
            ar.fill("cover", rect(*c, np.arctan2(d[1], d[0]), W, D), M.SOIL)
            n_removed -= 1

    def _house(self, ar, rng, c, yaw, W, D, large, epochs, change):
        """A house (gabled roof) or a block (flat roof); W along the street, D deep."""
        cor = rect(*c, yaw, W, D)
        hs = self.h(cor[:, 0], cor[:, 1])
        zg = float(np.max(hs))
        z0 = float(np.min(hs)) - 0.4
        wall_col = PALETTE["wall"][rng.integers(len(PALETTE["wall"]))]
        if large:
            H = rng.uniform(9.5, 19.0)
            fh = 3.0
            wall = self.part(wall_col, (fh, rng.uniform(2.2, 3.2), rng.uniform(1.2, 1.8), 1.4))
            roof = self.part(PALETTE["roof_flat"][rng.integers(len(PALETTE["roof_flat"]))])
            ze = zg + H
            oid = self.obj("building", epochs, change, [*cor.min(0), z0, *cor.max(0), ze + 2.5])
            walls, top, _ = box_quads(*c, yaw, W, D, z0, ze)
            self._quads(walls, M.WALL, wall, epochs)
            self._quads(top, M.ROOF_FLAT, roof, epochs)
            # parapet strip and roof boxes
            for _ in range(rng.integers(2, 6)):
                bx = c + rect(0, 0, yaw, W * 0.7, D * 0.6)[rng.integers(4)] * rng.uniform(0.1, 1.0)
                L2, W2 = rng.uniform(1.5, 4), rng.uniform(1.2, 3)
                hv = self.part((172, 172, 172))
                w2, t2, _ = box_quads(*bx, yaw, L2, W2, ze - 0.1, ze + rng.uniform(0.8, 2.2))
                self._quads(w2, M.HVAC, hv, epochs)
                self._quads(t2, M.HVAC, hv, epochs)
            return oid
        eave = rng.uniform(5.2, 7.5) if rng.random() < 0.7 else rng.uniform(3.0, 4.0)
        ze = zg + eave
        # ridge along the longer side (usually); roof pitch 30-48 deg
        if W >= D or rng.random() < 0.3:
            Lr, Wr, yr = W, D, yaw
        else:
            Lr, Wr, yr = D, W, yaw + np.pi / 2
        pitch = np.radians(rng.uniform(30, 48))
        rh = np.tan(pitch) * Wr / 2
        zr = ze + rh
        oid = self.obj(
            "building", epochs, change, [*cor.min(0) - 0.6, z0, *cor.max(0) + 0.6, zr + 1.2]
        )
        wall = self.part(wall_col, (2.8, rng.uniform(2.6, 3.6), rng.uniform(1.0, 1.4), 1.3))
        roof = self.part(PALETTE["roof_tiles"][rng.integers(len(PALETTE["roof_tiles"]))])
        d = np.array([np.cos(yr), np.sin(yr)])
        n = np.array([-d[1], d[0]])
        cc = np.asarray(c)
        walls, _, _ = box_quads(*cc, yr, Lr, Wr, z0, ze, top=False)
        self._quads(walls, M.WALL, wall, epochs)
        # gable triangles on the two short walls
        for sgn in (-1, 1):
            e = cc + sgn * d * Lr / 2
            p1 = [*(e - n * Wr / 2), ze]
            p2 = [*(e + n * Wr / 2), ze]
            top = [*e, zr]
            V = np.array([p1, p2, top]) if sgn > 0 else np.array([p2, p1, top])
            tu = (V[1] - V[0]) / np.linalg.norm(V[1] - V[0])
            org = V[0] - np.array([0, 0, ze - z0])
            self.acc.add(V, [[0, 1, 2]], M.WALL, obj=wall, mapping=MAP_FRAME, origin=org[None],
                         tu=tu[None], tv=np.array([[0.0, 0.0, 1.0]]), epochs=epochs)  # fmt: skip
        o, og = 0.5, 0.35  # eave and gable overhangs
        drop = o * np.tan(pitch)
        planes = []
        for sgn in (-1, 1):
            e0 = [*(cc - d * (Lr / 2 + og) + sgn * n * (Wr / 2 + o)), ze - drop]
            e1 = [*(cc + d * (Lr / 2 + og) + sgn * n * (Wr / 2 + o)), ze - drop]
            r1 = [*(cc + d * (Lr / 2 + og)), zr]
            r0 = [*(cc - d * (Lr / 2 + og)), zr]
            q = [e0, e1, r1, r0] if sgn < 0 else [e1, e0, r0, r1]
            planes.append(q)
        planes = np.array(planes)
        self._quads(planes, M.ROOF_TILES, roof, epochs)
        # chimney and solar panels
        if rng.random() < 0.6:
            along = rng.uniform(-0.35, 0.35) * Lr
            acr = rng.uniform(-0.3, 0.3) * Wr
            p = cc + d * along + n * acr
            zroof = zr - abs(acr) * np.tan(pitch)
            ch = self.part((140, 72, 58))
            w2, t2, _ = box_quads(*p, yr, 0.55, 0.55, zroof - 0.3, zr + 0.9)
            self._quads(w2, M.CHIMNEY, ch, epochs)
            self._quads(t2, M.CHIMNEY, ch, epochs)
        if rng.random() < 0.3:
            sgn = rng.choice([-1, 1])
            a0, a1 = -0.35 * Lr, 0.35 * Lr
            s0, s1 = 0.2 * Wr / 2, 0.85 * Wr / 2
            z = lambda s_: zr - s_ * np.tan(pitch) + 0.08  # noqa: E731
            q = [[*(cc + d * a0 + sgn * n * s1), z(s1)], [*(cc + d * a1 + sgn * n * s1), z(s1)],
                 [*(cc + d * a1 + sgn * n * s0), z(s0)], [*(cc + d * a0 + sgn * n * s0), z(s0)]]  # fmt: skip
            if sgn > 0:
                q = [q[1], q[0], q[3], q[2]]
            sol = self.part((30, 40, 72))
            self._quads(np.array([q]), M.SOLAR, sol, epochs)
        return oid

    def _quads(self, corners, mat, part, epochs, mapping=MAP_FRAME):
        corners = np.asarray(corners, float).reshape(-1, 4, 3)
        if len(corners) == 0:
            return
        V, F = quads(corners)
        o, tu, tv = frames_for_quads(corners)
        self.acc.add(V, F, mat, obj=part, mapping=mapping, origin=o, tu=tu, tv=tv, epochs=epochs)

    def _shed(self, rng, c, yaw, epochs):
        z = float(np.min(self.h(*rect(*c, yaw, 3, 2.4).T))) - 0.2
        zt = float(np.max(self.h(*rect(*c, yaw, 3, 2.4).T))) + rng.uniform(2.0, 2.6)
        part = self.part(PALETTE["shed"][rng.integers(len(PALETTE["shed"]))], (9, 99, 0, 0))
        roof = self.part(PALETTE["roof_flat"][rng.integers(len(PALETTE["roof_flat"]))])
        cor = rect(*c, yaw, 3, 2.4)
        self.obj("shed", epochs, "none", [*cor.min(0), z, *cor.max(0), zt])
        w, t, _ = box_quads(*c, yaw, 3.0, 2.4, z, zt)
        self._quads(w, M.SHED, part, epochs)
        self._quads(t, M.ROOF_FLAT, roof, epochs)

    def _hedge(self, ar, rng, c, yaw, L):
        cor = rect(*c, yaw, L, 0.9)
        if not ar.is_free(cor, OCC_HARD):
            return
        ar.fill("occ", cor, OCC_SOFT | OCC_BUILDING, bits=True)
        z = float(np.min(self.h(*cor.T))) - 0.2
        zt = float(np.max(self.h(*cor.T))) + rng.uniform(1.2, 1.9)
        part = self.part(PALETTE["bush"][rng.integers(len(PALETTE["bush"]))])
        self.obj("hedge", ("video", "lidar"), "none", [*cor.min(0), z, *cor.max(0), zt])
        w, t, _ = box_quads(*c, yaw, L, 0.9, z, zt)
        for q in (w, t):
            self._quads(q, M.BUSH, part, ("video", "lidar"), mapping=MAP_TRIPLANAR)

    def _park_lot(self, ar, rng, mid, yaw, W, dl):
        d = np.array([np.cos(yaw), np.sin(yaw)])
        n = np.array([-d[1], d[0]])
        for k in range(int(W // 2.6)):
            if rng.random() < 0.55:
                p = mid + d * (-W / 2 + 1.3 + k * 2.6) + n * rng.uniform(-0.2, 0.2) * dl
                self._car(rng, p, yaw + np.pi / 2 + rng.normal(0, 0.03), ("video",), "moved")
            if rng.random() < 0.5:
                p = mid + d * (-W / 2 + 1.3 + k * 2.6) + n * rng.uniform(-0.2, 0.2) * dl
                self._car(stream(self.seed, "lidar-cars", ar.spec.name, k, float(p[0])), p,
                          yaw + np.pi / 2, ("lidar",), "moved")  # fmt: skip

    # -- vehicles ----------------------------------------------------------------------------
    def _car(self, rng, c, yaw, epochs, change):
        L, W = rng.uniform(4.0, 4.9), rng.uniform(1.7, 1.9)
        z = float(np.min(self.h(*rect(*c, yaw, L, W).T))) + 0.12
        col = PALETTE["car"][rng.integers(len(PALETTE["car"]))]
        body = self.part(col)
        glass = self.part((24, 29, 34))
        hb = rng.uniform(0.75, 0.95)
        hc = rng.uniform(0.5, 0.65) if rng.random() < 0.85 else rng.uniform(0.9, 1.2)
        cor = rect(*c, yaw, L, W)
        self.obj("vehicle", epochs, change, [*cor.min(0), z - 0.2, *cor.max(0), z + hb + hc])
        w, t, _ = box_quads(*c, yaw, L, W, z, z + hb)
        self._quads(w, M.CAR_BODY, body, epochs)
        self._quads(t, M.CAR_BODY, body, epochs)
        d = np.array([np.cos(yaw), np.sin(yaw)])
        cc = np.asarray(c) - d * rng.uniform(0.1, 0.4)
        lc = L * (0.52 if hc < 0.8 else 0.75)
        w, t, _ = box_quads(*cc, yaw, lc, W * 0.88, z + hb - 0.02, z + hb + hc)
        self._quads(w, M.CAR_GLASS, glass, epochs)
        self._quads(t, M.CAR_BODY, body, epochs)

    def _vehicles(self, ar: Area, roads: Roads):
        """Parked cars along streets; the two epochs get independent sets."""
        spec = ar.spec
        for epoch in ("video", "lidar"):
            rng = stream(self.seed, "cars", ar.spec.name, epoch)
            slots = []  # (x, y, yaw, segment)
            for s in range(roads.n):
                if roads.kind[s] not in (ROAD_STREET, ROAD_MAIN):
                    continue
                A, L, d, nrm, yaw = roads.segment(s)
                t = np.arange(rng.uniform(4, 8), L - 4, 6.5)
                for side in (-1, 1):
                    park = rng.random(len(t)) < spec.parked_car_prob
                    p = A + d * t[park, None] + side * nrm * (roads.hw[s] - 1.15)
                    for q in p:
                        slots.append((q[0], q[1], yaw + (np.pi if side < 0 else 0), s))
            if not slots:
                continue
            S = np.array(slots)
            x, y, seg = S[:, 0], S[:, 1], S[:, 3].astype(np.int64)
            ok = ar.contains(x, y, 5.0) & ar.in_settlement(x, y)
            # not at junctions: the road under the car and 3 m before/after is its own
            d = np.c_[np.cos(S[:, 2]), np.sin(S[:, 2])]
            for k in (-3.0, 0.0, 3.0):
                sg, *_ = roads.query(x + k * d[:, 0], y + k * d[:, 1])
                ok &= sg == seg
            for i in np.flatnonzero(ok):
                self._car(rng, S[i, :2], S[i, 2], (epoch,), "moved")

    # -- vegetation --------------------------------------------------------------------------
    def _trees(self, ar: Area, roads: Roads, rng, lakes):
        spec = ar.spec
        lid = self.p.lidar
        cands = []  # (x, y, kind, scale)
        area_ha = (2 * ar.half) ** 2 / 1e4
        # gardens and parks inside the settlement
        n = rng.poisson(spec.garden_trees_per_ha * area_ha)
        pts = np.array([ar.cx, ar.cy]) + rng.uniform(-ar.half, ar.half, (n, 2))
        ins = ar.in_settlement(pts[:, 0], pts[:, 1])
        for p in pts[ins]:
            cands.append(
                (
                    p[0],
                    p[1],
                    "conifer" if rng.random() < spec.conifer_frac * 0.5 else "tree",
                    rng.uniform(0.7, 1.15),
                )
            )
        # field trees
        n = rng.poisson(spec.field_trees_per_ha * area_ha)
        for _ in range(n):
            p = (ar.cx + rng.uniform(-ar.half, ar.half), ar.cy + rng.uniform(-ar.half, ar.half))
            cands.append((*p, "tree", rng.uniform(0.9, 1.3)))
        # street trees: rows along main roads, some along streets
        for s in range(roads.n):
            if roads.kind[s] not in (ROAD_MAIN, ROAD_STREET):
                continue
            main = roads.kind[s] == ROAD_MAIN
            if not main and rng.random() > 0.45:
                continue
            A, L, d, nrm, _ = roads.segment(s)
            for t in np.arange(rng.uniform(0, 12), L, rng.uniform(11, 16)):
                for side in (-1, 1):
                    p = A + d * t + side * nrm * (roads.hw[s] + roads.sidewalk[s] + 1.4)
                    if ar.contains(p[0], p[1], 3) and rng.random() < (0.75 if main else 0.5):
                        cands.append((*p, "street", rng.uniform(0.7, 0.95)))
        # forests: jittered grid
        for fx, fy, r in ar.forests:
            sp = np.sqrt(1e4 / spec.forest_trees_per_ha)
            g = np.arange(-r, r + sp, sp)
            GX, GY = np.meshgrid(g, g)
            GX = GX.ravel() + rng.uniform(-0.45, 0.45, GX.size) * sp
            GY = GY.ravel() + rng.uniform(-0.45, 0.45, GY.size) * sp
            rr = np.hypot(GX, GY)
            keep = rr < r * (1 + 0.12 * np.cos(3 * np.arctan2(GY, GX) + fx))
            for gx, gy in zip(GX[keep], GY[keep], strict=True):
                kind = "conifer" if rng.random() < spec.conifer_frac else "forest"
                cands.append((fx + gx, fy + gy, kind, rng.uniform(0.8, 1.25)))
        # bushes in the settlement
        nb = rng.poisson(spec.garden_trees_per_ha * 2.5 * area_ha)
        for _ in range(nb):
            p = (ar.cx + rng.uniform(-ar.half, ar.half), ar.cy + rng.uniform(-ar.half, ar.half))
            if ar.in_settlement(np.array([p[0]]), np.array([p[1]]))[0]:
                cands.append((*p, "bush", rng.uniform(0.6, 1.4)))
        if spec.default_cover == "meadow":  # shrubs scattered over the meadows
            for _ in range(rng.poisson(spec.field_trees_per_ha * 3 * area_ha)):
                p = (ar.cx + rng.uniform(-ar.half, ar.half), ar.cy + rng.uniform(-ar.half, ar.half))
                cands.append((*p, "bush", rng.uniform(0.8, 1.8)))
        for x, y, kind, sc in cands:
            if not ar.contains(x, y, 4.0):
                continue
            r_need = 1.2 if kind == "bush" else (2.0 if kind in ("forest", "conifer") else 2.5)
            foot = _circle(x, y, r_need, 8)
            bits = OCC_HARD if kind in ("street", "forest", "conifer") else OCC_HARD | OCC_SOFT
            if not ar.is_free(foot, bits):
                continue
            ar.fill("occ", _circle(x, y, 0.8 if kind != "bush" else 0.6, 8), OCC_SOFT, bits=True)
            u = rng.random()
            if kind == "bush":
                self._bush(rng, x, y, sc, ("video", "lidar"), "none")
                continue
            if u < lid.new_tree_frac:
                self._tree(rng, x, y, kind, sc, ("video",), "new")
            else:
                seed_t = int(rng.integers(1 << 31))
                self._tree(np.random.default_rng(seed_t), x, y, kind, sc, ("video",), "grown")
                g = lid.tree_growth * rng.uniform(0.92, 1.05)
                self._tree(np.random.default_rng(seed_t), x, y, kind, sc * g, ("lidar",), "grown")
        # trees cut before the video
        n_cut = int(round(lid.removed_tree_frac * len(cands)))
        for _ in range(n_cut):
            x, y = ar.cx + rng.uniform(-ar.half, ar.half), ar.cy + rng.uniform(-ar.half, ar.half)
            if ar.contains(x, y, 4.0) and ar.is_free(_circle(x, y, 2.5, 8)):
                ar.fill("occ", _circle(x, y, 0.8, 8), OCC_SOFT, bits=True)
                self._tree(rng, x, y, "tree", rng.uniform(0.8, 1.1), ("lidar",), "removed")

    def _tree(self, rng, x, y, kind, sc, epochs, change):
        z = float(self.h(x, y))
        if kind == "conifer":
            H = rng.uniform(10, 17) * sc
            r = rng.uniform(2.0, 3.0) * sc
            col = PALETTE["conifer"][rng.integers(len(PALETTE["conifer"]))]
            part = self.part(col)
            trunk = self.part((92, 72, 52))
            self.obj("tree", epochs, change, [x - r, y - r, z - 0.3, x + r, y + r, z + H])
            Vt, Ft = prism(x, y, z - 0.3, z + 0.3 * H, 0.22 * sc)
            self.acc.add(Vt, Ft, M.TRUNK, obj=trunk, mapping=MAP_TRIPLANAR, epochs=epochs)
            for z0f, z1f, rf in ((0.2, 0.7, 1.0), (0.45, 0.88, 0.75), (0.68, 1.0, 0.5)):
                V, F = cone(x, y, z + z0f * H, z + z1f * H, r * rf * rng.uniform(0.9, 1.1), 14)
                V[:-2, :2] += rng.normal(0, 0.12 * r, (len(V) - 2, 2))
                VN = vertex_normals(V, F)
                self.acc.add(V, F, M.CONIFER, obj=part, mapping=MAP_TRIPLANAR, VN=VN, epochs=epochs)
            return
        if kind == "forest":
            H = rng.uniform(12, 20) * sc
            rh = rng.uniform(3.0, 4.5) * sc
        elif kind == "street":
            H = rng.uniform(9, 13) * sc
            rh = rng.uniform(3.0, 4.2) * sc
        else:
            H = rng.uniform(7, 15) * sc
            rh = rng.uniform(2.4, 4.8) * sc
        rv = rh * rng.uniform(0.75, 1.05)
        zc = z + H - rv
        col = PALETTE["canopy"][rng.integers(len(PALETTE["canopy"]))]
        col = tuple(np.clip(np.array(col) * rng.uniform(0.85, 1.15), 0, 255))
        part = self.part(col)
        trunk = self.part((92, 72, 52))
        self.obj(
            "tree",
            epochs,
            change,
            [x - rh * 1.3, y - rh * 1.3, z - 0.3, x + rh * 1.3, y + rh * 1.3, z + H],
        )
        Vt, Ft = prism(x, y, z - 0.3, zc, 0.18 + 0.03 * rh)
        self.acc.add(Vt, Ft, M.TRUNK, obj=trunk, mapping=MAP_TRIPLANAR, epochs=epochs)
        # lumpy crown: a few overlapping lobes, each displaced
        n_lobes = 2 if kind == "forest" else int(rng.integers(3, 6))
        Vs, Fs = unit_icosphere(1)
        Vl, Fl, Nl = [], [], []
        off = 0
        for k in range(n_lobes):
            if k == 0:
                cen, rr = np.zeros(3), 1.0
            else:
                dvec = rng.normal(size=3) * [1, 1, 0.5]
                dvec /= np.linalg.norm(dvec)
                cen, rr = dvec * rng.uniform(0.35, 0.55), rng.uniform(0.55, 0.75)
            disp = 1 + rng.normal(0, 0.07, len(Vs))
            V = (Vs * (disp * rr)[:, None] + cen) * [rh, rh, rv] + [x, y, zc]
            Vl.append(V)
            Fl.append(Fs + off)
            Nl.append(vertex_normals(V, Fs))
            off += len(V)
        V, F = np.concatenate(Vl), np.concatenate(Fl)
        self.acc.add(
            V, F, M.CANOPY, obj=part, mapping=MAP_TRIPLANAR, VN=np.concatenate(Nl), epochs=epochs
        )

    def _bush(self, rng, x, y, sc, epochs, change):
        z = float(self.h(x, y))
        r = rng.uniform(0.8, 1.6) * sc
        hv = r * rng.uniform(0.6, 0.9)
        col = PALETTE["bush"][rng.integers(len(PALETTE["bush"]))]
        part = self.part(col)
        self.obj("bush", epochs, change, [x - r, y - r, z - 0.3, x + r, y + r, z + 1.6 * hv])
        Vs, Fs = unit_icosphere(1)
        disp = 1 + rng.normal(0, 0.06, len(Vs))
        V = Vs * disp[:, None] * [r, r * rng.uniform(0.7, 1.0), hv] + [x, y, z + 0.6 * hv]
        self.acc.add(V, Fs, M.BUSH, obj=part, mapping=MAP_TRIPLANAR, VN=vertex_normals(V, Fs),
                     epochs=epochs)  # fmt: skip


def _rot(ar: Area, u, v):
    c, s = np.cos(ar.angle), np.sin(ar.angle)
    return (ar.cx + c * u - s * v, ar.cy + s * u + c * v)


def _circle(x, y, r, n=24, rng=None, wobble=0.0):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rr = r * (1 + (wobble * np.sin(3 * a + (rng.uniform(0, 6) if rng is not None else 0))))
    return np.c_[x + rr * np.cos(a), y + rr * np.sin(a)]
