"""GDEM pre-flight set-up of TanDepth (paper, "Pre-flight Setup") and its tiled store.

Pipeline (``prepare``)::

    GeoTIFF --rasterio, windowed to the AOI, nodata -> NaN--> DemGrid (source CRS, source datum)
      --pyproj always_xy--> scene projected CRS, minus the global shift  (horizontal)
      --VerticalShift--> scene vertical datum: none | offset | geoid grid | pyproj (no ballpark)
      --check_datum--> compare with LiDAR ground / flight log; a tens-of-metres gap is an error
      --grid_triangles + densify--> triangles in grid-index space, area-weighted seeded samples
      --TileStore.write--> OUT/tiles/r{row}_c{col}.npz + OUT/grid.npz + OUT/index.json (last)

Conventions (DESIGN.md section 4): world = projected CRS minus ``global_shift``, z up, metres;
every artefact records CRS, shift and vertical datum (``index.json``).

Vertical datum. ``z_scene = z_dem + offset``. With equal datums nothing is done. Otherwise one of:
an explicit constant ``offset_m``; a geoid grid (GeoTIFF of the undulation N, geoid height above
the WGS84 ellipsoid: ellipsoidal = orthometric + N), whose sign follows from which side is
ellipsoidal; or a pyproj transformation built with ``allow_ballpark=False``. pyproj here has no
grids, so the last one usually fails -- and that is the point: with ``allow_ballpark=True`` it
would silently return the input heights (a "ballpark" no-op), off by the 40-50 m of the geoid in
Europe. We refuse and ask for an offset or a grid instead.

Tiles. A regular grid of square tiles in world xy (``tile_size`` metres). A quadtree adapts to
uneven point density; densified GDEM points are uniform by construction, so a flat grid gives
the same pruning with an O(1) tile lookup and no tree on disk. Points near a camera are found by
a disc (+ optional heading wedge) test on the tiles, then the same exact test on the points.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = [
    "FORMAT",
    "normalize_datum",
    "is_ellipsoidal",
    "product_vertical_datum",
    "DemGrid",
    "read_dem",
    "VerticalShift",
    "resolve_vertical_shift",
    "WorldFrame",
    "DemSurface",
    "dem_surface",
    "grid_triangles",
    "densify",
    "DatumCheck",
    "check_datum",
    "read_lidar_ground",
    "TileStore",
    "view_query",
    "altitude_sync",
    "agl_from_absolute",
    "read_flight_log",
    "flight_log_heights",
    "prepare",
    "prepare_scene",
    "scene_reference",
    "scene_gdem_source",
    "stated_vertical_offset",
    "PrepareConfig",
    "register",
]

FORMAT = "uavid3d-gdem-tiles"
FORMAT_VERSION = "1.0"

# -- vertical datums ---------------------------------------------------------------------------
_ELLIPSOIDAL = {"ellipsoidal", "wgs84", "wgs 84", "epsg:4979", "epsg:4326", "ellipsoid", "hae",
                "wgs84-ellipsoid", "wgs84 ellipsoid", "gps"}  # fmt: skip
# Vertical CRS codes for the pyproj attempt (compound with EPSG:4326 horizontally).
_VERTICAL_EPSG = {"EGM2008": 3855, "EGM96": 5773, "DHHN2016": 7837, "DHHN92": 5783,
                  "NAVD88": 5703, "EVRF2007": 5621, "EVRF2019": 9389}  # fmt: skip


def normalize_datum(name) -> str:
    """Canonical spelling of a vertical datum name: ``"ellipsoidal"`` for WGS84 ellipsoidal
    heights, else the upper-cased name without spaces/dashes (``"EGM2008"``, ``"DHHN2016"``)."""
    if name is None:
        raise InputError("vertical datum is not given")
    s = str(name).strip()
    low = s.lower()
    if low in _ELLIPSOIDAL or "ellipsoid" in low or "4979" in low:
        return "ellipsoidal"
    u = s.upper().replace(" ", "").replace("-", "").replace("_", "")
    for k in _VERTICAL_EPSG:
        if u.startswith(k):  # "EGM2008HEIGHT", "DHHN2016HEIGHT"
            return k
    if u.startswith("EPSG:"):
        code = int(u[5:])
        for k, v in _VERTICAL_EPSG.items():
            if v == code:
                return k
        if code in (4979, 4326):
            return "ellipsoidal"
    return u


def is_ellipsoidal(name) -> bool:
    return normalize_datum(name) == "ellipsoidal"


def product_vertical_datum(path) -> str | None:
    """The vertical datum a GeoTIFF declares: the vertical part of a compound CRS, else a tag
    whose name mentions a vertical datum (``VERTICAL_DATUM``, ``vertical_datum``...). None when
    the product does not say (then the caller must)."""
    import rasterio
    from pyproj import CRS

    with rasterio.open(path) as ds:
        tags = {k.lower(): v for k, v in {**ds.tags(1), **ds.tags()}.items()}
        crs = CRS.from_user_input(ds.crs.to_wkt()) if ds.crs else None
    if crs is not None and crs.is_compound:
        for sub in crs.sub_crs_list:
            if sub.is_vertical:
                return normalize_datum(sub.name.replace(" height", ""))
    for key in ("vertical_datum", "verticaldatum", "vertical_crs", "height_datum", "vdatum",
                "height_type"):  # fmt: skip
        if key in tags:
            return normalize_datum(tags[key])
    return None


@dataclass
class VerticalShift:
    """How DEM heights become scene heights: ``z_scene = z_dem + delta(lon, lat)``.

    ``method``: ``none`` (same datum), ``offset`` (constant ``offset_m``), ``grid`` (geoid
    undulation grid ``grid_path`` times ``grid_sign``) or ``pyproj`` (a non-ballpark
    transformation between the two compound CRSs)."""

    source_datum: str
    target_datum: str
    method: str
    offset_m: float = 0.0
    grid_path: str | None = None
    grid_sign: float = 0.0
    pyproj_description: str | None = None

    def delta(self, lon, lat, z=None) -> np.ndarray:
        lon = np.asarray(lon, dtype=np.float64)
        lat = np.asarray(lat, dtype=np.float64)
        if self.method == "none":
            return np.zeros_like(lon)
        if self.method == "offset":
            return np.full_like(lon, self.offset_m)
        if self.method == "grid":
            return self.grid_sign * _sample_grid(self.grid_path, lon, lat)
        if self.method == "pyproj":
            t = _pyproj_vertical(self.source_datum, self.target_datum)
            z0 = np.zeros_like(lon) if z is None else np.asarray(z, dtype=np.float64)
            _, _, z1 = t.transform(lon, lat, z0)
            d = np.asarray(z1) - z0
            if not np.all(np.isfinite(d[np.isfinite(z0)])):
                raise InputError(f"pyproj vertical transformation {t.description} gave no value")
            return d
        raise ValueError(f"unknown vertical shift method {self.method!r}")

    def record(self) -> dict:
        d = asdict(self)
        if self.grid_path:
            d["grid_sha256"] = _sha256(self.grid_path)
        return d


def _compound(datum: str):
    from pyproj import CRS

    if datum == "ellipsoidal":
        return CRS.from_epsg(4979)
    if datum in _VERTICAL_EPSG:
        return CRS.from_user_input(f"EPSG:4326+{_VERTICAL_EPSG[datum]}")
    raise InputError(f"no EPSG code known for vertical datum {datum!r}")


def _pyproj_vertical(src: str, dst: str):
    from pyproj import Transformer

    # allow_ballpark=False: without the geoid grid pyproj would otherwise return a "ballpark"
    # transformation that leaves heights unchanged (measured here: EGM2008 <-> WGS84 is a no-op).
    return Transformer.from_crs(_compound(src), _compound(dst), always_xy=True,
                                allow_ballpark=False, only_best=True)  # fmt: skip


def resolve_vertical_shift(
    dem_datum, scene_datum, *, offset_m=None, geoid_grid=None
) -> VerticalShift:
    """Decide how DEM heights reach the scene datum, explicitly, or refuse.

    Args:
        dem_datum, scene_datum: datum names (see :func:`normalize_datum`).
        offset_m: constant added to DEM heights (e.g. -N for ellipsoidal -> orthometric with
            geoid undulation N); wins over everything else when given.
        geoid_grid: GeoTIFF (EPSG:4326) of the geoid undulation N in metres; needs exactly one
            of the two datums to be ellipsoidal.

    Raises:
        InputError when the datums differ and neither an offset nor a grid is given and pyproj
        cannot do it without a ballpark (no-op) transformation.
    """
    src, dst = normalize_datum(dem_datum), normalize_datum(scene_datum)
    if offset_m is not None:
        return VerticalShift(src, dst, "offset", offset_m=float(offset_m))
    if src == dst:
        if geoid_grid is not None:
            raise InputError(f"--geoid-grid given but DEM and scene share the datum {src}")
        return VerticalShift(src, dst, "none")
    if geoid_grid is not None:
        if (src == "ellipsoidal") == (dst == "ellipsoidal"):
            raise InputError(f"a geoid grid converts between ellipsoidal and one geoid; {src} -> "
                             f"{dst} needs an explicit --vertical-offset")  # fmt: skip
        if not Path(geoid_grid).exists():
            raise InputError(f"{geoid_grid}: geoid grid not found")
        # ellipsoidal = orthometric + N
        sign = -1.0 if src == "ellipsoidal" else 1.0
        return VerticalShift(src, dst, "grid", grid_path=str(geoid_grid), grid_sign=sign)
    from pyproj.exceptions import ProjError

    try:
        t = _pyproj_vertical(src, dst)
    except (ProjError, InputError) as e:
        raise InputError(
            f"DEM heights are {src}, the scene's are {dst}, and pyproj has no transformation "
            f"between them without a ballpark (which would silently leave heights unchanged; "
            f"the geoid is 40-50 m in Europe). Pass an explicit --vertical-offset METRES "
            f"(z_scene = z_dem + offset) or --geoid-grid N.tif [{type(e).__name__}]"
        ) from None
    return VerticalShift(src, dst, "pyproj", pyproj_description=t.description)


def _sample_grid(path, lon, lat) -> np.ndarray:
    """Bilinear sample of a single-band EPSG:4326 GeoTIFF at lon/lat (NaN outside/nodata)."""
    import rasterio

    with rasterio.open(path) as ds:
        if ds.crs is None or not ds.crs.is_geographic:
            raise InputError(f"{path}: geoid grid must be in geographic coordinates (EPSG:4326)")
        a = ds.read(1, masked=True).astype(np.float64).filled(np.nan)
        inv = _affine_inv(tuple(ds.transform))
    c, r = _affine(inv, lon, lat)
    v = _bilinear(a, np.asarray(r) - 0.5, np.asarray(c) - 0.5)
    if not np.all(np.isfinite(v)):
        raise InputError(f"{path}: geoid grid does not cover every DEM point")
    return v


def _bilinear(a, r, c) -> np.ndarray:
    """Bilinear interpolation of grid ``a`` at fractional (row, col) of the node centres; NaN
    outside the grid or next to a NaN node."""
    r = np.asarray(r, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    H, W = a.shape
    # Accept the last row/column exactly (r == H-1) by clamping the cell index.
    r0 = np.clip(np.floor(r), 0, max(H - 2, 0)).astype(np.int64)
    c0 = np.clip(np.floor(c), 0, max(W - 2, 0)).astype(np.int64)
    fr, fc = r - r0, c - c0
    inside = (r >= -1e-9) & (r <= H - 1 + 1e-9) & (c >= -1e-9) & (c <= W - 1 + 1e-9)
    r1 = np.minimum(r0 + 1, H - 1)
    c1 = np.minimum(c0 + 1, W - 1)
    v = (a[r0, c0] * (1 - fr) * (1 - fc) + a[r0, c1] * (1 - fr) * fc
         + a[r1, c0] * fr * (1 - fc) + a[r1, c1] * fr * fc)  # fmt: skip
    return np.where(inside, v, np.nan)


def _affine(coeffs, x, y):
    """(x', y') = A (x, y, 1) for rasterio/affine coefficients (a, b, c, d, e, f); written out
    because ``Affine * arrays`` is deprecated in affine 2.x."""
    a, b, c, d, e, f = coeffs[:6]
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    return a * x + b * y + c, d * x + e * y + f


def _affine_inv(coeffs):
    from affine import Affine

    return tuple(~Affine(*coeffs[:6]))[:6]


def _sha256(path, chunk=1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


# -- reading -----------------------------------------------------------------------------------
@dataclass
class DemGrid:
    """A window of a DEM raster. ``z`` (rows, cols) float64 in the source datum, NaN = nodata;
    ``transform`` is the window's affine (pixel corner -> source CRS); node i, j sits at the
    pixel centre ``transform * (j + 0.5, i + 0.5)``."""

    z: np.ndarray
    transform: tuple  # affine coefficients (a, b, c, d, e, f)
    crs_wkt: str
    path: str
    window: tuple[int, int, int, int]  # row_off, col_off, height, width
    nodata: float | None
    vertical_datum: str | None

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        rows, cols = self.z.shape
        jj, ii = np.meshgrid(np.arange(cols) + 0.5, np.arange(rows) + 0.5)
        return _affine(self.transform, jj, ii)


def read_dem(path, *, bounds=None, bounds_crs=None, pad: int = 1) -> DemGrid:
    """Read band 1 of a DEM GeoTIFF, windowed to ``bounds`` (xmin, ymin, xmax, ymax in
    ``bounds_crs``, default the raster's CRS) plus ``pad`` pixels; nodata becomes NaN."""
    import rasterio
    from pyproj import CRS, Transformer
    from rasterio.windows import Window

    path = str(path)
    if not Path(path).exists():
        raise InputError(f"{path}: DEM not found")
    try:
        ds = rasterio.open(path)
    except rasterio.errors.RasterioIOError as e:
        raise InputError(f"{path}: not a readable raster ({e})") from None
    with ds:
        if ds.crs is None:
            raise InputError(f"{path}: the DEM has no CRS")
        row0, col0, h, w = 0, 0, ds.height, ds.width
        if bounds is not None:
            b = tuple(float(v) for v in bounds)
            if bounds_crs is not None:
                t = Transformer.from_crs(CRS.from_user_input(bounds_crs),
                                         CRS.from_user_input(ds.crs.to_wkt()), always_xy=True)  # fmt: skip
                b = t.transform_bounds(*b, densify_pts=21)
            inv = _affine_inv(tuple(ds.transform))
            cs, rs = _affine(inv, [b[0], b[2], b[0], b[2]], [b[1], b[1], b[3], b[3]])
            c0 = max(int(np.floor(np.min(cs))) - pad, 0)
            c1 = min(int(np.ceil(np.max(cs))) + pad, ds.width)
            r0 = max(int(np.floor(np.min(rs))) - pad, 0)
            r1 = min(int(np.ceil(np.max(rs))) + pad, ds.height)
            if c1 - c0 < 2 or r1 - r0 < 2:
                raise InputError(f"{path}: the area of interest {bounds} does not overlap the DEM")
            row0, col0, h, w = r0, c0, r1 - r0, c1 - c0
        win = Window(col0, row0, w, h)
        z = ds.read(1, window=win, masked=True).astype(np.float64).filled(np.nan)
        tr = ds.window_transform(win)
        nodata = ds.nodata
        crs_wkt = ds.crs.to_wkt()
    return DemGrid(z=z, transform=tuple(tr)[:6], crs_wkt=crs_wkt, path=path,
                   window=(row0, col0, h, w), nodata=nodata,
                   vertical_datum=product_vertical_datum(path))  # fmt: skip


# -- world frame, surface ----------------------------------------------------------------------
@dataclass
class WorldFrame:
    """The scene's world frame: projected CRS minus ``shift`` (x, y, z), heights in ``datum``."""

    crs: str
    shift: tuple[float, float, float]
    datum: str

    @classmethod
    def from_meta(cls, meta) -> WorldFrame:
        return cls(meta.crs, tuple(float(v) for v in meta.global_shift),
                   normalize_datum(meta.vertical_datum))  # fmt: skip


def _transformer(src_wkt, dst):
    from pyproj import CRS, Transformer

    return Transformer.from_crs(CRS.from_user_input(src_wkt), CRS.from_user_input(dst),
                                always_xy=True)  # fmt: skip


@dataclass
class DemSurface:
    """The DEM nodes in the world frame, and bilinear heights at world xy (interpolated in the
    DEM's own grid-index space, which is exact for the raster whatever the projection).

    ``z`` (rows, cols): world z (scene datum minus shift_z), NaN = nodata. ``x``, ``y``: world
    coordinates of the nodes. ``transform``/``crs_wkt``: the source grid, for the inverse map."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    transform: tuple
    crs_wkt: str
    frame: WorldFrame

    def _rc(self, x, y):
        t = _transformer(self.frame.crs, self.crs_wkt)
        sx, sy = t.transform(np.asarray(x, np.float64) + self.frame.shift[0],
                             np.asarray(y, np.float64) + self.frame.shift[1])  # fmt: skip
        c, r = _affine(_affine_inv(self.transform), sx, sy)
        return np.asarray(r) - 0.5, np.asarray(c) - 0.5

    def height(self, x, y) -> np.ndarray:
        """World z of the DEM surface at world (x, y), NaN outside or at nodata."""
        r, c = self._rc(x, y)
        return _bilinear(self.z, r, c)

    def nearest_node(self, x, y) -> np.ndarray:
        """World (x, y, z) of the DEM node horizontally closest to each query point (the
        paper's "GDEM point horizontally closest"), among the 4 around it in grid space."""
        r, c = self._rc(np.atleast_1d(x), np.atleast_1d(y))
        H, W = self.z.shape
        best = np.full((len(r), 3), np.nan)
        bestd = np.full(len(r), np.inf)
        for dr in (0, 1):
            for dc in (0, 1):
                ri = np.clip(np.floor(r).astype(np.int64) + dr, 0, H - 1)
                ci = np.clip(np.floor(c).astype(np.int64) + dc, 0, W - 1)
                zz = self.z[ri, ci]
                d = (self.x[ri, ci] - x) ** 2 + (self.y[ri, ci] - y) ** 2
                d = np.where(np.isfinite(zz), d, np.inf)
                better = d < bestd
                bestd = np.where(better, d, bestd)
                best[better] = np.c_[self.x[ri, ci], self.y[ri, ci], zz][better]
        outside = (r < -0.5) | (r > H - 0.5) | (c < -0.5) | (c > W - 0.5)
        best[outside] = np.nan
        return best


def dem_surface(dem: DemGrid, frame: WorldFrame, vshift: VerticalShift) -> DemSurface:
    """Reproject the DEM nodes to the world frame and apply the vertical shift."""
    from pyproj import CRS

    sx, sy = dem.centres()
    t = _transformer(dem.crs_wkt, frame.crs)
    X, Y = t.transform(sx, sy)
    src = CRS.from_user_input(dem.crs_wkt)
    if src.is_geographic:
        lon, lat = sx, sy
    else:
        lon, lat = _transformer(dem.crs_wkt, "EPSG:4326").transform(sx, sy)
    ok = np.isfinite(dem.z)
    dz = np.zeros_like(dem.z)
    if vshift.method != "none" and ok.any():
        dz[ok] = vshift.delta(np.asarray(lon)[ok], np.asarray(lat)[ok], dem.z[ok])
    z = dem.z + dz - frame.shift[2]
    return DemSurface(np.asarray(X) - frame.shift[0], np.asarray(Y) - frame.shift[1], z,
                      dem.transform, dem.crs_wkt, frame)  # fmt: skip


# -- densification -----------------------------------------------------------------------------
def grid_triangles(valid: np.ndarray) -> np.ndarray:
    """Triangles of a raster's nodes, built in grid-index space: each cell with four valid
    corners gives two triangles (split along the (i, j)-(i+1, j+1) diagonal), a cell with three
    gives one. No triangle spans more than one cell, so nodata holes and concave borders stay
    empty -- a Delaunay over the reprojected nodes would fill the convex hull with slivers.

    Args:
        valid: (rows, cols) bool.
    Returns:
        (T, 3) int64 indices into the row-major flattened grid.
    """
    v = np.asarray(valid, dtype=bool)
    if v.ndim != 2:
        raise ValueError(f"valid must be (rows, cols), got {v.shape}")
    R, C = v.shape
    if R < 2 or C < 2:
        return np.zeros((0, 3), np.int64)
    idx = np.arange(R * C).reshape(R, C)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]  # a b / c d
    va, vb, vc, vd = v[:-1, :-1], v[:-1, 1:], v[1:, :-1], v[1:, 1:]
    tris = []
    # Full cells: (a, b, d) and (a, d, c).
    full = va & vb & vc & vd
    tris += [np.stack([a[full], b[full], d[full]], 1), np.stack([a[full], d[full], c[full]], 1)]
    # Three-corner cells: the triangle of the three valid corners.
    three = (va.astype(int) + vb + vc + vd) == 3
    for miss, keep in ((va, (b, d, c)), (vb, (a, d, c)), (vc, (a, b, d)), (vd, (a, b, c))):
        m = three & ~miss
        tris.append(np.stack([k[m] for k in keep], 1))
    return np.concatenate(tris).astype(np.int64)


def densify(nodes: np.ndarray, triangles: np.ndarray, density: float = 0.05, *, seed: int = 0,
            area: str = "surface", chunk: int = 1 << 20) -> np.ndarray:  # fmt: skip
    """Sample points on a triangulated surface at ``density`` points per square metre.

    Allocation is area-weighted and systematic: triangle i gets ``floor(D_i + u) - floor(D_{i-1}
    + u)`` points, with ``D_i`` the cumulative expected count and one seeded ``u ~ U[0, 1)``; so
    the total is ``round(density * area)`` within one, every triangle gets the floor or the ceil
    of its expectation (no holes from random clustering) and the result is reproducible. Inside
    a triangle the positions are uniform (``sqrt`` barycentric trick), seeded. CloudCompare's
    "sample points on mesh" (what the paper used) does the same with plain random allocation;
    no library here offers it (open3d's sampler takes a count, not a density, and no seed
    offset per chunk), so it is written out.

    Args:
        nodes: (M, 3) world coordinates (float64).
        triangles: (T, 3) int indices into ``nodes`` (from :func:`grid_triangles`).
        density: points per m^2.
        area: ``"surface"`` (3D triangle area, CloudCompare's convention) or ``"horizontal"``
            (map-view area: uniform density seen from above).
    Returns:
        (N, 3) float64 points.
    """
    if not density > 0:
        raise InputError(f"density must be > 0 points/m^2, got {density}")
    if area not in ("surface", "horizontal"):
        raise ValueError(f"area must be 'surface' or 'horizontal', got {area!r}")
    P = np.asarray(nodes, dtype=np.float64)
    T = np.asarray(triangles, dtype=np.int64)
    if len(T) == 0:
        return np.zeros((0, 3))
    e1 = P[T[:, 1]] - P[T[:, 0]]
    e2 = P[T[:, 2]] - P[T[:, 0]]
    if area == "surface":
        A = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    else:
        A = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    rng = np.random.default_rng(seed)
    u = rng.random()
    cum = np.floor(np.cumsum(A * density) + u)
    counts = np.diff(np.concatenate([[np.floor(u)], cum])).astype(np.int64)
    tri_of = np.repeat(np.arange(len(T)), counts)
    out = np.empty((len(tri_of), 3))
    for k, s in enumerate(range(0, len(tri_of), chunk)):
        ti = tri_of[s : s + chunk]
        r = np.random.default_rng([seed, k]).random((len(ti), 2))
        sq = np.sqrt(r[:, 0:1])
        w1 = sq * (1 - r[:, 1:2])
        w2 = sq * r[:, 1:2]
        out[s : s + chunk] = P[T[ti, 0]] + w1 * e1[ti] + w2 * e2[ti]
    return out


# -- datum check -------------------------------------------------------------------------------
@dataclass
class DatumCheck:
    """DEM minus reference heights at the reference points (world z, metres)."""

    source: str
    n: int
    median_m: float
    mad_m: float
    tol_m: float
    ok: bool
    message: str

    def record(self) -> dict:
        return asdict(self)


def check_datum(surface: DemSurface, ref_xyz, *, tol_m: float = 10.0, source: str = "lidar",
                min_points: int = 3) -> DatumCheck:  # fmt: skip
    """Compare the DEM (already in the scene datum) with reference ground heights (LiDAR ground
    points, or ground positions of a flight log) in world coordinates.

    A DEM is a surface model with metres of noise, so single points say little; the median of
    the differences does: a median beyond ``tol_m`` (default 10 m; TanDEM-X is good to a few
    metres, the geoid in Europe is 40-50 m) is reported as a datum mismatch (``ok=False``) with
    the offset that would remove it."""
    ref = np.asarray(ref_xyz, dtype=np.float64).reshape(-1, 3)
    h = surface.height(ref[:, 0], ref[:, 1])
    d = h - ref[:, 2]
    d = d[np.isfinite(d)]
    if len(d) < min_points:
        return DatumCheck(source, len(d), float("nan"), float("nan"), tol_m, False,
                          f"datum check against {source}: only {len(d)} reference points "
                          f"inside the DEM, cannot check")  # fmt: skip
    med = float(np.median(d))
    mad = float(1.4826 * np.median(np.abs(d - med)))
    ok = abs(med) <= tol_m
    if ok:
        msg = (f"datum check against {source}: DEM - reference = {med:+.2f} m median "
               f"(robust sd {mad:.2f} m, {len(d)} points), within {tol_m} m")  # fmt: skip
    else:
        msg = (f"vertical datum mismatch: DEM - {source} = {med:+.2f} m median (robust sd "
               f"{mad:.2f} m, {len(d)} points), beyond {tol_m} m. The DEM's vertical datum or "
               f"the scene's is wrong (a geoid undulation?); pass --vertical-offset "
               f"{-med:+.2f} after checking which one, or fix the declared datum")  # fmt: skip
    return DatumCheck(source, len(d), med, mad, tol_m, ok, msg)


def read_lidar_ground(paths, frame: WorldFrame, *, max_points: int = 200_000, seed: int = 0,
                      las_crs=None) -> np.ndarray:  # fmt: skip
    """Ground points (ASPRS class 2; all points when none is classified) of LAS/LAZ files in
    world coordinates, read in chunks and subsampled to ``max_points``. Heights are taken to be
    in the scene datum (the scene is registered on this LiDAR)."""
    import laspy

    rng = np.random.default_rng(seed)
    parts = []
    for p in [paths] if isinstance(paths, (str, os.PathLike)) else paths:
        with laspy.open(p) as f:
            crs = las_crs or f.header.parse_crs()
            if crs is None:
                raise InputError(f"{p}: LAS file has no CRS; pass its CRS")
            t = _transformer(crs.to_wkt() if hasattr(crs, "to_wkt") else str(crs), frame.crs)
            for pts in f.chunk_iterator(2_000_000):
                cls = np.asarray(pts.classification)
                keep = cls == 2 if np.any(cls == 2) else np.ones(len(cls), bool)
                x, y, z = (np.asarray(pts.x)[keep], np.asarray(pts.y)[keep],
                           np.asarray(pts.z)[keep])  # fmt: skip
                if len(x) > max_points:
                    sel = rng.choice(len(x), max_points, replace=False)
                    x, y, z = x[sel], y[sel], z[sel]
                X, Y = t.transform(x, y)
                parts.append(np.c_[np.asarray(X) - frame.shift[0], np.asarray(Y) - frame.shift[1],
                                   z - frame.shift[2]])  # fmt: skip
    if not parts:
        return np.zeros((0, 3))
    out = np.concatenate(parts)
    if len(out) > max_points:
        out = out[rng.choice(len(out), max_points, replace=False)]
    return out


# -- tiles -------------------------------------------------------------------------------------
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
    from .camera import camera_center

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
        from .store import atomic_write_json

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
        from .camera import camera_center

        C = camera_center(cam_from_world)
        return float(agl_from_absolute(C[2], C[0], C[1], self.surface))


def _atomic_npz(path, **arrays):
    import io

    from .store import atomic_write_bytes

    buf = io.BytesIO()
    np.savez(buf, **arrays)  # uncompressed: a tile loads in about a millisecond
    atomic_write_bytes(path, buf.getvalue())


# -- altitude ----------------------------------------------------------------------------------
def altitude_sync(rel_alt_ref: float, ref_xy, surface: DemSurface, *, ref_agl: float = 0.0,
                  method: str = "nearest") -> float:  # fmt: skip
    """Altitude Sync (paper, "Pre-flight Setup"): the shift that turns a relative altitude log
    into the scene's height datum, from one moment where the height above ground is known
    (``ref_agl``: 0 while standing on the ground, or a known hover height).

    ``shift = ground(ref_xy) + ref_agl - rel_alt_ref``; absolute = relative + shift. ``ground``
    is the DEM node horizontally closest to the reference position (``method="nearest"``, the
    paper's choice) or the bilinear DEM height (``"bilinear"``). Heights are world z."""
    x, y = float(ref_xy[0]), float(ref_xy[1])
    if method == "nearest":
        g = float(surface.nearest_node(x, y)[0, 2])
    elif method == "bilinear":
        g = float(surface.height(np.array([x]), np.array([y]))[0])
    else:
        raise ValueError(f"method must be 'nearest' or 'bilinear', got {method!r}")
    if not np.isfinite(g):
        raise InputError(f"altitude sync: reference position {ref_xy} is outside the DEM")
    return g + float(ref_agl) - float(rel_alt_ref)


def agl_from_absolute(z_abs, x, y, surface: DemSurface):
    """Above-ground height from absolute height (world z) and the DEM directly below."""
    g = surface.height(np.atleast_1d(np.asarray(x, np.float64)),
                       np.atleast_1d(np.asarray(y, np.float64)))  # fmt: skip
    out = np.asarray(z_abs, np.float64) - g
    return out if np.ndim(z_abs) or np.ndim(x) else float(np.squeeze(out))


def read_flight_log(path) -> dict:
    """A flight log CSV with columns ``time_s, image, lat, lon, abs_alt_m, rel_alt_m`` (the
    synthetic world's and the usual DJI-style export): dict of arrays (``image`` a list)."""
    import csv

    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: flight log not found")
    with open(p, newline="") as f:
        rows = list(csv.DictReader(f))
    need = ("lat", "lon", "rel_alt_m")
    if not rows or any(k not in rows[0] for k in need):
        raise InputError(f"{p}: flight log needs the columns {need}")
    out = {k: np.array([float(r[k]) if r.get(k) not in (None, "") else np.nan for r in rows])
           for k in ("time_s", "lat", "lon", "abs_alt_m", "rel_alt_m") if k in rows[0]}  # fmt: skip
    out["image"] = [r.get("image", "") for r in rows]
    return out


def flight_log_heights(log: dict, surface: DemSurface, *, takeoff_row: int = 0,
                       takeoff_agl: float = 0.0, method: str = "nearest") -> dict:  # fmt: skip
    """Altitude Sync of a relative (barometric) log on the DEM and the AGL of every record.

    The take-off record (``takeoff_row``, at ``takeoff_agl`` above ground: 0 on the ground)
    fixes ``shift = ground(take-off) + takeoff_agl - rel_alt(take-off)``; then absolute world
    z = rel_alt + shift and AGL = z - DEM below the record's position. Returns a dict with
    ``x, y, z, agl`` arrays (world frame) and ``shift``."""
    fr = surface.frame
    t = _transformer("EPSG:4326", fr.crs)
    X, Y = t.transform(np.asarray(log["lon"]), np.asarray(log["lat"]))
    x = np.asarray(X) - fr.shift[0]
    y = np.asarray(Y) - fr.shift[1]
    rel = np.asarray(log["rel_alt_m"], np.float64)
    shift = altitude_sync(rel[takeoff_row], (x[takeoff_row], y[takeoff_row]), surface,
                          ref_agl=takeoff_agl, method=method)  # fmt: skip
    z = rel + shift
    return {"x": x, "y": y, "z": z, "agl": z - surface.height(x, y), "shift": shift,
            "image": list(log.get("image", []))}  # fmt: skip


# -- the whole preparation -----------------------------------------------------------------------
@dataclass
class PrepareConfig:
    density: float = 0.05
    seed: int = 0
    tile_size: float = 250.0
    area: str = "surface"
    margin_m: float = 600.0
    datum_tol_m: float = 10.0
    dem_datum: str | None = None
    vertical_offset_m: float | None = None
    geoid_grid: str | None = None
    extra: dict = field(default_factory=dict)


def prepare(dem_path, out, *, frame: WorldFrame, bounds_world, config: PrepareConfig | None = None,
            reference: tuple[str, np.ndarray] | None = None, overwrite: bool = False) -> TileStore:  # fmt: skip
    """DEM GeoTIFF -> tile store at ``out`` for the world frame ``frame``.

    Args:
        bounds_world: (xmin, ymin, xmax, ymax) area of interest in world coordinates.
        reference: optional (source name, (N, 3) world ground points) for the datum check; a
            mismatch raises :class:`InputError` (never passed through).
        overwrite: rebuild even when ``out`` holds a store made with the same inputs.
    """
    cfg = config or PrepareConfig()
    out = Path(out)
    fingerprint = _fingerprint(dem_path, frame, bounds_world, cfg)
    if not overwrite and (out / "index.json").exists():
        try:
            old = TileStore(out)
            if old.index.get("fingerprint") == fingerprint:
                return old
        except InputError:
            pass
    b = np.asarray(bounds_world, np.float64)
    proj_bounds = (b[0] + frame.shift[0], b[1] + frame.shift[1], b[2] + frame.shift[0],
                   b[3] + frame.shift[1])  # fmt: skip
    dem = read_dem(dem_path, bounds=proj_bounds, bounds_crs=frame.crs)
    dem_datum = cfg.dem_datum or dem.vertical_datum
    if dem_datum is None:
        raise InputError(f"{dem_path}: the DEM does not declare its vertical datum; pass "
                         f"--dem-datum (TanDEM-X: ellipsoidal, Copernicus GLO-30: EGM2008)")  # fmt: skip
    vs = resolve_vertical_shift(dem_datum, frame.datum, offset_m=cfg.vertical_offset_m,
                                geoid_grid=cfg.geoid_grid)  # fmt: skip
    surf = dem_surface(dem, frame, vs)
    valid = np.isfinite(surf.z)
    if not valid.any():
        raise InputError(f"{dem_path}: only nodata inside the area of interest")
    checks = []
    if reference is not None:
        chk = check_datum(surf, reference[1], tol_m=cfg.datum_tol_m, source=reference[0])
        checks.append(chk.record())
        if not chk.ok and chk.n >= 3:
            raise InputError(f"{dem_path}: {chk.message}")
    nodes = np.stack([surf.x, surf.y, surf.z], -1).reshape(-1, 3)
    tris = grid_triangles(valid)
    pts = densify(nodes, tris, cfg.density, seed=cfg.seed, area=cfg.area)
    meta = {"fingerprint": fingerprint,
            "dem": {"path": str(Path(dem_path).resolve()), "sha256": _sha256(dem_path),
                    "crs_wkt": dem.crs_wkt, "window": list(dem.window), "nodata": dem.nodata,
                    "vertical_datum": normalize_datum(dem_datum),
                    "n_nodes": int(valid.sum()), "n_nodata": int((~valid).sum())},
            "vertical": vs.record(), "datum_checks": checks,
            "densify": {"density_pts_m2": cfg.density, "seed": cfg.seed, "area": cfg.area,
                        "triangulation": "grid-index", "n_triangles": int(len(tris)),
                        "n_points": int(len(pts))},
            "bounds_world": [float(v) for v in b], "versions": _versions(), **cfg.extra}  # fmt: skip
    return TileStore.write(out, pts, frame=frame, tile_size=cfg.tile_size, surface=surf, meta=meta)


def _fingerprint(dem_path, frame, bounds, cfg) -> str:
    d = {"dem": _sha256(dem_path), "frame": asdict(frame), "bounds": [float(v) for v in bounds],
         "cfg": {k: v for k, v in asdict(cfg).items()}, "v": FORMAT_VERSION}  # fmt: skip
    if cfg.geoid_grid:
        d["grid"] = _sha256(cfg.geoid_grid)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _versions() -> dict:
    from importlib import metadata

    out = {}
    for dist in ("uavid3d", "rasterio", "pyproj", "numpy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def _scene_bounds(scene, margin_m: float) -> tuple[float, float, float, float]:
    from .camera import camera_center

    C = np.array([camera_center(f.cam_from_world) for f in scene.frames])
    if len(C) == 0:
        raise InputError(f"{scene.dir}: scene has no frames; give --bounds")
    return (C[:, 0].min() - margin_m, C[:, 1].min() - margin_m, C[:, 0].max() + margin_m,
            C[:, 1].max() + margin_m)  # fmt: skip


def scene_gdem_source(scene) -> dict:
    """The GDEM entry of a scene's ``scene.json`` ``sources``, normalised to a dict with
    ``tiles`` (a prepared store) or ``path`` (one GeoTIFF), paths resolved against the scene
    folder, ``vertical_datum`` of the DEM and, where the scene states it, the explicit
    ``vertical_offset_m``: either given on the entry, or derived from ``sources.geoid.offset_m``
    (N, with ``h_ellipsoidal = H + N``) when exactly one of DEM and scene is ellipsoidal.

    Accepted forms: ``"gdem": "dem.tif"``, ``{"path": ...}``, ``{"files": [...]}``,
    ``{"tiles": "prepared/"}`` (also under the keys ``dem`` / ``gdem_tiles``)."""
    src = scene.meta.sources or {}
    g = None
    for key in ("gdem", "dem", "gdem_tiles"):
        if key in src:
            g = src[key]
            break
    if g is None:
        raise InputError(f"{scene.dir / 'scene.json'}: sources has no 'gdem' entry; TanDepth "
                         f"needs the scene's GDEM (GeoTIFF or prepared tiles)")  # fmt: skip
    g = {"path": g} if isinstance(g, str) else dict(g)
    if "files" in g and "path" not in g:
        files = g.pop("files")
        files = [files] if isinstance(files, str) else list(files)
        if len(files) != 1:
            raise InputError(f"{scene.dir / 'scene.json'}: {len(files)} GDEM files; mosaic them "
                             f"first (gdalbuildvrt) and name the .vrt")  # fmt: skip
        g["path"] = files[0]
    for k in ("path", "tiles", "geoid_grid"):
        if g.get(k):
            p = Path(g[k])
            g[k] = str(p if p.is_absolute() else (scene.dir / p).resolve())
    path = g.get("path")
    if path and (Path(path).is_dir() or path.endswith(".json")):
        g["tiles"] = g.pop("path")
    if g.get("vertical_offset_m") is None and g.get("vertical_datum"):
        off, note = stated_vertical_offset(scene, g["vertical_datum"])
        if off is not None:
            g["vertical_offset_m"], g["vertical_offset_from"] = off, note
    return g


def stated_vertical_offset(scene, dem_datum) -> tuple[float | None, str | None]:
    """The DEM -> scene offset that the scene itself states: ``sources.geoid.offset_m`` is the
    undulation N (``h_ellipsoidal = H + N``), usable when exactly one of the DEM's and the
    scene's datums is ellipsoidal (-N or +N). (None, None) otherwise."""
    geoid = (scene.meta.sources or {}).get("geoid")
    if not isinstance(geoid, dict) or geoid.get("offset_m") is None or dem_datum is None:
        return None, None
    dem_e = is_ellipsoidal(dem_datum)
    if dem_e == is_ellipsoidal(scene.meta.vertical_datum):
        return None, None
    n = float(geoid["offset_m"])
    return (-n if dem_e else n), f"sources.geoid.offset_m = {n} ({geoid.get('definition', '')})"


def _lidar_paths(entry, base: Path) -> list[Path]:
    if isinstance(entry, dict):
        entry = entry.get("files") or entry.get("paths") or entry.get("path")
    items = entry if isinstance(entry, (list, tuple)) else [entry]
    out = []
    for it in items:
        p = Path(it)
        p = p if p.is_absolute() else base / p
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in (".las", ".laz"))
        elif p.exists():
            out.append(p)
    return out


def scene_reference(scene, frame: WorldFrame) -> tuple[str, np.ndarray] | None:
    """Reference ground heights of a scene for the datum check, the first available of: LiDAR
    ground points (``sources.lidar``), the take-off points of the flight logs
    (``sources.flightlog``, GPS height taken to the scene datum with ``sources.geoid``), the
    ground below each camera from ``frames.csv`` (camera z minus ``agl_m``). None if none."""
    from .camera import camera_center

    src = scene.meta.sources or {}
    if src.get("lidar"):
        paths = _lidar_paths(src["lidar"], scene.dir)
        if paths:
            crs = src["lidar"].get("crs") if isinstance(src["lidar"], dict) else None
            from pyproj import CRS

            return ("lidar", read_lidar_ground(paths, frame, max_points=50_000,
                                               las_crs=CRS.from_user_input(crs) if crs else None))  # fmt: skip
    # Flight logs: GPS (ellipsoidal) height of the take-off point, which is on the ground, taken
    # to the scene datum with the scene's stated geoid offset.
    fl, geoid = src.get("flightlog"), src.get("geoid")
    if isinstance(fl, dict) and isinstance(geoid, dict) and geoid.get("offset_m") is not None \
            and not is_ellipsoidal(frame.datum):  # fmt: skip
        files = fl.get("files", {})
        files = files.values() if isinstance(files, dict) else files
        ref = []
        for rel in files:
            p = Path(rel) if Path(rel).is_absolute() else scene.dir / rel
            if not p.exists():
                continue
            log = read_flight_log(p)
            if "abs_alt_m" not in log:
                continue
            X, Y = _transformer("EPSG:4326", frame.crs).transform(log["lon"][0], log["lat"][0])
            ref.append([X - frame.shift[0], Y - frame.shift[1],
                        log["abs_alt_m"][0] - float(geoid["offset_m"]) - frame.shift[2]])  # fmt: skip
        if ref:
            return ("flight log take-off (GPS height - geoid offset)", np.array(ref))
    ref = []
    for f in scene.frames:
        if np.isfinite(f.agl_m):
            C = camera_center(f.cam_from_world)
            ref.append([C[0], C[1], C[2] - f.agl_m])
    return ("frames (camera z - agl_m)", np.array(ref)) if ref else None


def prepare_scene(scene, *, cache_dir=None, config: PrepareConfig | None = None,
                  out=None, reference="auto") -> TileStore:  # fmt: skip
    """The GDEM tile store of a published scene: its prepared tiles when ``sources`` names them,
    else its GeoTIFF prepared on first use and cached under ``cache_dir`` (keyed by the DEM's
    checksum and every parameter, so a changed input is never served stale). ``reference``:
    "auto" checks the vertical datum against :func:`scene_reference`; None skips the check;
    or a (name, points) pair."""
    g = scene_gdem_source(scene)
    if g.get("tiles"):
        return TileStore(g["tiles"])
    cfg = config or PrepareConfig()
    cfg = PrepareConfig(**{**asdict(cfg),
                           "dem_datum": cfg.dem_datum or g.get("vertical_datum"),
                           "vertical_offset_m": cfg.vertical_offset_m
                           if cfg.vertical_offset_m is not None else g.get("vertical_offset_m"),
                           "geoid_grid": cfg.geoid_grid or g.get("geoid_grid"),
                           "extra": {**cfg.extra, "scene": scene.scene_id,
                                     "vertical_offset_from": g.get("vertical_offset_from")}})  # fmt: skip
    frame = WorldFrame.from_meta(scene.meta)
    bounds = _scene_bounds(scene, cfg.margin_m)
    if isinstance(reference, str) and reference == "auto":
        reference = scene_reference(scene, frame)
    if out is None:
        base = Path(cache_dir) if cache_dir else _default_cache()
        out = base / f"{scene.scene_id}-{_fingerprint(g['path'], frame, bounds, cfg)}"
    return prepare(g["path"], out, frame=frame, bounds_world=bounds, config=cfg,
                   reference=reference)  # fmt: skip


def _default_cache() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "uavid3d" / "gdem"


# -- CLI ---------------------------------------------------------------------------------------
def register(sub) -> None:
    p = sub.add_parser("gdem", help="prepare GDEM tiles for TanDepth, show their info",
                       description="GDEM pre-flight set-up: reproject, shift, datum, densify, "
                       "tile (paper 'Pre-flight Setup').")  # fmt: skip
    gs = p.add_subparsers(dest="gdem_command", metavar="SUBCOMMAND")
    pp = gs.add_parser("prepare", help="DEM GeoTIFF -> densified tiles in a scene's world frame")
    pp.add_argument("dem", help="DEM GeoTIFF (e.g. a TanDEM-X or Copernicus tile)")
    pp.add_argument("--scene", required=True, help="scene folder (scene.json, frames.csv)")
    pp.add_argument("--out", help="tile folder (default SCENE_DIR/../gdem_tiles/<scene>)")
    pp.add_argument("--density", type=float, default=0.05, help="points per m^2 (default 0.05)")
    pp.add_argument("--seed", type=int, default=0)
    pp.add_argument("--tile-size", type=float, default=250.0, help="tile side in metres")
    pp.add_argument("--area", choices=("surface", "horizontal"), default="surface")
    pp.add_argument(
        "--margin",
        type=float,
        default=600.0,
        help="metres around the camera positions (default 600)",
    )
    pp.add_argument(
        "--bounds",
        type=float,
        nargs=4,
        metavar=("XMIN", "YMIN", "XMAX", "YMAX"),
        help="area of interest in world coordinates instead of the cameras + margin",
    )
    pp.add_argument("--dem-datum", help="vertical datum of the DEM when it does not declare it "
                    "(ellipsoidal, EGM2008, ...)")  # fmt: skip
    pp.add_argument(
        "--vertical-offset", type=float, help="metres added to DEM heights to reach the scene datum"
    )
    pp.add_argument("--geoid-grid", help="GeoTIFF of the geoid undulation N (EPSG:4326)")
    pp.add_argument("--lidar", nargs="+", help="LAS/LAZ files to check the vertical datum with")
    pp.add_argument(
        "--datum-tol",
        type=float,
        default=10.0,
        help="largest accepted median DEM - reference gap in metres (default 10)",
    )
    pp.add_argument("--overwrite", action="store_true")
    pp.set_defaults(func=_cli_prepare)
    pi = gs.add_parser("info", help="describe a tile store (folder or index.json) or a DEM")
    pi.add_argument("path")
    pi.add_argument("--json", action="store_true")
    pi.set_defaults(func=_cli_info)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _cli_prepare(a) -> int:
    from .store import read_scene

    scene = read_scene(a.scene)
    frame = WorldFrame.from_meta(scene.meta)
    cfg = PrepareConfig(density=a.density, seed=a.seed, tile_size=a.tile_size, area=a.area,
                        margin_m=a.margin, datum_tol_m=a.datum_tol, dem_datum=a.dem_datum,
                        vertical_offset_m=a.vertical_offset, geoid_grid=a.geoid_grid)  # fmt: skip
    if a.vertical_offset is None and a.geoid_grid is None:
        # The offset the scene states (its sources.geoid) is explicit too; say it is used.
        dem_datum = a.dem_datum or product_vertical_datum(a.dem)
        off, note = stated_vertical_offset(scene, dem_datum)
        if off is not None:
            cfg.vertical_offset_m = off
            cfg.extra["vertical_offset_from"] = note
            print(f"vertical offset {off:+.3f} m from the scene's {note}")
    bounds = tuple(a.bounds) if a.bounds else _scene_bounds(scene, a.margin)
    ref = None
    if a.lidar:
        ref = ("lidar", read_lidar_ground(a.lidar, frame))
    else:
        ref = scene_reference(scene, frame)
    out = Path(a.out) if a.out else scene.dir.parent / "gdem_tiles" / scene.scene_id
    st = prepare(a.dem, out, frame=frame, bounds_world=bounds, config=cfg, reference=ref,
                 overwrite=a.overwrite)  # fmt: skip
    print(_describe(st.index, st.root))
    return 0


def _describe(ix: dict, root) -> str:
    d = ix.get("densify", {})
    v = ix.get("vertical", {})
    lines = [f"tiles      {root}",
             f"crs        {ix['crs']}  shift {ix['global_shift']}  datum {ix['vertical_datum']}",
             f"dem        {ix.get('dem', {}).get('path')}  datum "
             f"{ix.get('dem', {}).get('vertical_datum')}",
             f"vertical   {v.get('method')} {v.get('source_datum')} -> {v.get('target_datum')}"
             + (f" offset {v['offset_m']:+.3f} m" if v.get("method") == "offset" else "")
             + (f" grid {v['grid_path']}" if v.get("method") == "grid" else ""),
             f"densify    {d.get('density_pts_m2')} pts/m^2 seed {d.get('seed')} "
             f"({d.get('area')} area, {d.get('n_triangles')} triangles)",
             f"points     {ix['n_points']} in {len(ix['tiles'])} tiles of "
             f"{ix['tiling']['tile_size']} m"]  # fmt: skip
    for c in ix.get("datum_checks", []):
        lines.append(f"check      {c['message']}")
    return "\n".join(lines)


def _cli_info(a) -> int:
    p = Path(a.path)
    if p.suffix.lower() in (".tif", ".tiff"):
        import rasterio

        if not p.exists():
            raise InputError(f"{p}: not found")
        with rasterio.open(p) as ds:
            info = {"path": str(p), "crs": ds.crs.to_string() if ds.crs else None,
                    "size": [ds.height, ds.width], "res": list(ds.res), "nodata": ds.nodata,
                    "bounds": list(ds.bounds), "dtype": ds.dtypes[0],
                    "vertical_datum": product_vertical_datum(p)}  # fmt: skip
        if a.json:
            print(json.dumps(info, indent=2))
        else:
            for k, v in info.items():
                print(f"{k:15s} {v}")
        return 0
    st = TileStore(p)
    if a.json:
        print(json.dumps({k: v for k, v in st.index.items() if k != "tiles"}
                         | {"n_tiles": len(st)}, indent=2, default=str))  # fmt: skip
    else:
        print(_describe(st.index, st.root))
    return 0
