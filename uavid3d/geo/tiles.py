"""The GDEM tile store: densified points on disk as a grid of tiles, with quick retrieval near a
camera.

Tiles. A regular grid of square tiles in world xy (``tile_size`` metres). A quadtree adapts to
uneven point density; densified GDEM points are uniform by construction, so a flat grid gives
the same pruning with an O(1) tile lookup and no tree on disk. Points near a camera are found by
a disc (+ optional heading wedge) test on the tiles, then the same exact test on the points.
"""

from __future__ import annotations

import io
import json
from collections import OrderedDict
from pathlib import Path

import numpy as np

from ..camera import camera_center
from ..errors import InputError
from ..store import atomic_write_bytes, atomic_write_json
from .altitude import agl_from_absolute
from .crs import WorldFrame
from .dem import DemSurface

__all__ = ["FORMAT", "FORMAT_VERSION", "TileStore", "WorldFrame", "view_query"]

FORMAT = "uavid3d-gdem-tiles"
FORMAT_VERSION = "1.0"


def _wedge_normals(heading_deg, half_angle_deg):
    """Inward normals of the two edges of a horizontal wedge (azimuth clockwise from +y)."""
    out = []
    for sgn in (-1, 1):
        a = np.radians(heading_deg + sgn * half_angle_deg)
        edge = np.array([np.sin(a), np.cos(a)])  # direction of the edge
        n = np.array([-edge[1], edge[0]]) * sgn  # rotate towards the inside
        out.append(n)
    return out


def _in_view(xy, center, radius, heading_deg, half_angle_deg) -> np.ndarray:
    """Exact predicate: horizontal distance <= radius and, when a heading is given, azimuth
    within +-half_angle of it. Shared by the tile query and the brute-force check."""
    d = np.asarray(xy, np.float64)[:, :2] - np.asarray(center, np.float64)[:2]
    ok = d[:, 0] ** 2 + d[:, 1] ** 2 <= radius * radius
    if heading_deg is not None and half_angle_deg is not None and half_angle_deg < 180:
        h = np.radians(heading_deg)
        fwd = np.array([np.sin(h), np.cos(h)])
        cosang = d @ fwd
        nrm = np.hypot(d[:, 0], d[:, 1])
        ok &= (cosang >= np.cos(np.radians(half_angle_deg)) * nrm) | (nrm == 0)
    return ok


def view_query(
    camera, cam_from_world, max_depth: float
) -> tuple[np.ndarray, float, float | None, float | None]:
    """Disc (+ wedge) that holds every world point projecting into ``camera`` with
    ``0 < z <= max_depth``: returns (centre xy, radius, heading_deg, half_angle_deg).

    Why it is exact (conservative): a viewing ray is a convex combination of the four corner
    rays (z = 1 in the camera), so its horizontal projection lies in the cone spanned by the
    corners' projections, and its length at depth z is at most z * max |corner ray|. When the
    corner projections do not fit in a half-plane (near-nadir views) no wedge is used."""
    T = np.asarray(cam_from_world, np.float64)
    C = camera_center(T)
    W, H = camera.width, camera.height
    corners = np.array([[0, 0], [W, 0], [0, H], [W, H]], np.float64)
    rays = np.c_[(corners[:, 0] - camera.cx) / camera.fx, (corners[:, 1] - camera.cy) / camera.fy,
                 np.ones(4)]  # fmt: skip
    radius = float(max_depth * np.linalg.norm(rays, axis=1).max())
    dirs = (rays @ T[:3, :3])[:, :2]  # R^T r: world directions, xy part
    n = np.linalg.norm(dirs, axis=1)
    dirs = dirs[n > 1e-9 * n.max()] if n.max() > 0 else dirs[:0]
    if len(dirs) == 0:
        return C[:2], radius, None, None
    mean = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    m = mean.sum(0)
    if np.linalg.norm(m) < 1e-9:
        return C[:2], radius, None, None
    m /= np.linalg.norm(m)
    cosang = mean @ m
    if cosang.min() <= 1e-6:  # spans a half-plane or more
        return C[:2], radius, None, None
    heading = float(np.degrees(np.arctan2(m[0], m[1])) % 360)
    half = float(np.degrees(np.arccos(np.clip(cosang.min(), -1, 1))) + 1e-6)
    return C[:2], radius, heading, half


class TileStore:
    """Densified GDEM points on disk as a grid of tiles, with quick retrieval near a camera.

    Layout of ``root``: ``index.json`` (written last: CRS, shift, datum, the DEM's checksum, the
    vertical handling, the datum check, densification and tiling parameters, one entry per
    tile), ``tiles/r{row}_c{col}.npz`` (``points``: (N, 3) float32 world coordinates) and
    ``grid.npz`` (the raw DEM nodes in world z for :meth:`ground_height`). Loaded tiles are kept
    in an LRU cache of ``cache_tiles`` tiles (consecutive video frames reuse them)."""

    def __init__(self, root, *, cache_tiles: int = 256):
        self.root = Path(root)
        if self.root.is_file():
            self.root = self.root.parent
        ipath = self.root / "index.json"
        if not ipath.exists():
            raise InputError(f"{ipath}: missing; run `uavid3d gdem prepare` first")
        try:
            self.index = json.loads(ipath.read_text())
        except json.JSONDecodeError as e:
            raise InputError(f"{ipath}: not valid JSON ({e})") from None
        if self.index.get("format") != FORMAT:
            raise InputError(f"{ipath}: not a {FORMAT} index")
        t = self.index["tiling"]
        self.tile_size = float(t["tile_size"])
        self.origin = np.array(t["origin"], np.float64)
        self._tiles = {(e["row"], e["col"]): e for e in self.index["tiles"]}
        self._cache: OrderedDict = OrderedDict()
        self._cache_tiles = cache_tiles
        self._surface = None

    # -- metadata
    @property
    def frame(self) -> WorldFrame:
        return WorldFrame(self.index["crs"], tuple(self.index["global_shift"]),
                          self.index["vertical_datum"])  # fmt: skip

    @property
    def n_points(self) -> int:
        return int(sum(e["n"] for e in self.index["tiles"]))

    def __len__(self):
        return len(self._tiles)

    # -- writing
    @classmethod
    def write(cls, root, points: np.ndarray, *, frame: WorldFrame, tile_size: float = 250.0,
              surface: DemSurface | None = None, meta: dict | None = None) -> TileStore:  # fmt: skip
        """Bin ``points`` (world coordinates) into tiles and write the store (index last)."""
        root = Path(root)
        (root / "tiles").mkdir(parents=True, exist_ok=True)
        (root / "index.json").unlink(missing_ok=True)
        for old in (root / "tiles").glob("r*_c*.npz"):  # a previous store's tiles
            old.unlink()
        P = np.asarray(points, dtype=np.float64)
        if len(P) and np.abs(P[:, :2]).max() > 1e6:
            raise InputError("points are far from the origin: subtract the global shift first "
                             "(float32 tiles would lose ~0.5 m at UTM northings)")  # fmt: skip
        origin = np.floor(P[:, :2].min(0) / tile_size) * tile_size if len(P) else np.zeros(2)
        rc = np.floor((P[:, :2] - origin) / tile_size).astype(np.int64)
        key = rc[:, 0] * (1 << 32) + rc[:, 1]  # col in the high bits, row in the low bits
        order = np.argsort(key, kind="stable")
        key_s = key[order]
        starts = np.flatnonzero(np.r_[True, key_s[1:] != key_s[:-1]])
        ends = np.r_[starts[1:], len(key_s)]
        entries = []
        for s, e in zip(starts, ends, strict=True):
            idx = order[s:e]
            col, row = int(rc[idx[0], 0]), int(rc[idx[0], 1])
            pts = P[idx].astype(np.float32)
            rel = f"tiles/r{row}_c{col}.npz"
            _atomic_npz(root / rel, points=pts)
            x0, y0 = origin + np.array([col, row]) * tile_size
            entries.append({"row": row, "col": col, "file": rel, "n": int(e - s),
                            "bounds": [float(x0), float(y0), float(x0 + tile_size),
                                       float(y0 + tile_size)],
                            "z_range": [float(pts[:, 2].min()), float(pts[:, 2].max())]})  # fmt: skip
        index = {"format": FORMAT, "format_version": FORMAT_VERSION, "crs": frame.crs,
                 "global_shift": [float(v) for v in frame.shift],
                 "vertical_datum": frame.datum,
                 "tiling": {"kind": "grid", "tile_size": float(tile_size),
                            "origin": [float(v) for v in origin]},
                 "n_points": int(len(P)), "tiles": entries, **(meta or {})}  # fmt: skip
        if surface is not None:
            _atomic_npz(root / "grid.npz", x=surface.x, y=surface.y, z=surface.z,
                        transform=np.array(surface.transform, np.float64))  # fmt: skip
            index["grid"] = {"file": "grid.npz", "crs_wkt": surface.crs_wkt,
                             "shape": list(surface.z.shape)}  # fmt: skip
        atomic_write_json(root / "index.json", index)
        return cls(root)

    # -- reading
    def _load(self, rc) -> np.ndarray:
        if rc in self._cache:
            self._cache.move_to_end(rc)
            return self._cache[rc]
        path = self.root / self._tiles[rc]["file"]
        try:
            with np.load(path, allow_pickle=False) as z:
                pts = z["points"]
        except (OSError, KeyError, ValueError) as e:
            raise InputError(f"{path}: unreadable tile ({e})") from None
        self._cache[rc] = pts
        if len(self._cache) > self._cache_tiles:
            self._cache.popitem(last=False)
        return pts

    def tiles_for(self, center, radius, heading_deg=None, half_angle_deg=None) -> list:
        """Keys (row, col) of the tiles that may hold points passing :meth:`query`'s test:
        the tile rectangle meets the disc, and is not wholly outside a wedge edge."""
        cx, cy = float(center[0]), float(center[1])
        ts = self.tile_size
        c0 = int(np.floor((cx - radius - self.origin[0]) / ts))
        c1 = int(np.floor((cx + radius - self.origin[0]) / ts))
        r0 = int(np.floor((cy - radius - self.origin[1]) / ts))
        r1 = int(np.floor((cy + radius - self.origin[1]) / ts))
        wedge = (_wedge_normals(heading_deg, half_angle_deg)
                 if heading_deg is not None and half_angle_deg is not None and half_angle_deg < 90
                 else None)  # fmt: skip
        out = []
        for r, c in self._tiles:
            if not (r0 <= r <= r1 and c0 <= c <= c1):
                continue
            x0, y0 = self.origin + np.array([c, r]) * ts
            dx = max(x0 - cx, 0.0, cx - (x0 + ts))
            dy = max(y0 - cy, 0.0, cy - (y0 + ts))
            if dx * dx + dy * dy > radius * radius:
                continue
            if wedge is not None:
                corners = np.array([[x0, y0], [x0 + ts, y0], [x0, y0 + ts], [x0 + ts, y0 + ts]])
                rel = corners - [cx, cy]
                # A convex wedge (half angle < 90) misses the tile when all corners lie outside
                # one edge's half-plane (a separating axis; conservative otherwise).
                if any(np.all(rel @ n < 0) for n in wedge):
                    continue
            out.append((r, c))
        return sorted(out)

    def query(self, center, radius: float, heading_deg: float | None = None,
              half_angle_deg: float | None = None) -> np.ndarray:  # fmt: skip
        """World points (float32 (N, 3)) within horizontal ``radius`` of ``center`` (x, y) and,
        when given, within ``half_angle_deg`` of azimuth ``heading_deg`` (clockwise from +y).
        The same predicate as a brute-force filter over every point (see the tests)."""
        keys = self.tiles_for(center, radius, heading_deg, half_angle_deg)
        if not keys:
            return np.zeros((0, 3), np.float32)
        pts = np.concatenate([self._load(k) for k in keys])
        return pts[_in_view(pts, center, radius, heading_deg, half_angle_deg)]

    def query_view(self, camera, cam_from_world, max_depth: float) -> np.ndarray:
        """Every stored point that can project into the camera with 0 < z <= max_depth
        (see :func:`view_query`), and a few more."""
        c, r, h, a = view_query(camera, cam_from_world, max_depth)
        return self.query(c, r, h, a)

    def all_points(self) -> np.ndarray:
        if not self._tiles:
            return np.zeros((0, 3), np.float32)
        return np.concatenate([self._load(k) for k in sorted(self._tiles)])

    @property
    def surface(self) -> DemSurface:
        if self._surface is None:
            g = self.index.get("grid")
            if g is None:
                raise InputError(f"{self.root}: no grid.npz; ground heights are not available")
            with np.load(self.root / g["file"], allow_pickle=False) as z:
                self._surface = DemSurface(z["x"], z["y"], z["z"], tuple(z["transform"]),
                                           g["crs_wkt"], self.frame)  # fmt: skip
        return self._surface

    def ground_height(self, x, y) -> np.ndarray:
        """World z of the (undensified) DEM at world (x, y), bilinear; NaN outside."""
        return self.surface.height(x, y)

    def agl(self, cam_from_world) -> float:
        """Height of a camera above the DEM ground directly below it (metres)."""
        C = camera_center(cam_from_world)
        return float(agl_from_absolute(C[2], C[0], C[1], self.surface))


def _atomic_npz(path, **arrays):
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # uncompressed: a tile loads in about a millisecond
    atomic_write_bytes(path, buf.getvalue())
