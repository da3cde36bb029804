"""DEM GeoTIFF reading (rasterio, windowed to the area of interest, nodata -> NaN) and the DEM
surface in the scene's world frame (pyproj always_xy, minus the global shift, in the scene's
vertical datum)."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .crs import WorldFrame, transformer
from .datums import VerticalShift, product_vertical_datum
from .raster import affine, affine_inv, bilinear

log = logging.getLogger(__name__)

__all__ = ["DemGrid", "read_dem", "dem_files", "dem_vertical_datum", "KNOWN_NODATA", "PLAUSIBLE_M", "dem_info", "DemSurface", "dem_surface"]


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
    files: list = field(default_factory=list)  # the DEM files the window was read from
    sources: list = field(default_factory=list)  # every file GDAL opened (a VRT's tiles too)
    n_known_nodata: int = 0  # cells at a known nodata value in a file that declares none
    n_implausible: int = 0  # heights outside PLAUSIBLE_M, made holes
    raster_type: list = field(default_factory=list)  # GeoTIFF AREA_OR_POINT of the files

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        rows, cols = self.z.shape
        jj, ii = np.meshgrid(np.arange(cols) + 0.5, np.arange(rows) + 0.5)
        return affine(self.transform, jj, ii)


# Heights a DEM product writes where it has none, used when the file declares no nodata value:
# TanDEM-X and Copernicus -32767, the usual -32768 / -9999, and the float32 minimum.
KNOWN_NODATA = (-32767.0, -32768.0, -9999.0, float(np.finfo(np.float32).min))
# Any height outside this range (metres) is a hole, whatever the file declares.
PLAUSIBLE_M = (-500.0, 9000.0)
DEM_EXTENSIONS = (".tif", ".tiff", ".vrt")


def dem_files(paths) -> list[Path]:
    """The DEM files of a path, a folder (its ``*.tif``, ``*.tiff``, ``*.vrt``) or a list of
    them; :class:`InputError` naming a missing path or an empty folder."""
    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    out: list[Path] = []
    for it in items:
        p = Path(it)
        if p.is_dir() and p.suffix.lower() not in DEM_EXTENSIONS:
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in DEM_EXTENSIONS and q.is_file())
            if not found:
                raise InputError(f"{p}: no DEM files ({', '.join(DEM_EXTENSIONS)}) in the folder")
            out += found
        elif p.is_dir():
            raise InputError(f"{p}: is a folder, not a DEM GeoTIFF")
        elif not p.exists():
            raise InputError(f"{p}: DEM not found")
        else:
            out.append(p)
    if not out:
        raise InputError("no DEM file given")
    return out


def _open(path: Path):
    import rasterio

    try:
        # GDAL's default, stated: a PixelIsPoint GeoTIFF's tie point is a pixel centre, so its
        # transform is moved by half a pixel (15 m at 1"); never ignored (GTIFF_POINT_GEO_IGNORE).
        with rasterio.Env(GTIFF_POINT_GEO_IGNORE=False):
            ds = rasterio.open(str(path))
    except (rasterio.errors.RasterioError, OSError) as e:
        raise InputError(f"{path}: not a readable raster ({e})") from None
    if ds.crs is None:
        ds.close()
        raise InputError(f"{path}: the DEM has no CRS (a GeoTIFF without georeferencing?)")
    try:
        ds.crs.to_wkt()
        transformer(ds.crs.to_wkt(), "EPSG:4326")
    except Exception as e:  # pyproj/rasterio CRS errors: a CRS that cannot be used
        ds.close()
        raise InputError(f"{path}: the DEM's CRS cannot be used ({type(e).__name__}: {e})") from None
    return ds


def _grid_of(dss, files) -> tuple[tuple, int, int]:
    """The common grid of several DEM rasters (same CRS, same pixel size, aligned): its affine
    and size; :class:`InputError` naming the tile that disagrees."""
    from .crs import same_crs

    t0 = dss[0].transform
    if t0.b != 0 or t0.d != 0:
        raise InputError(f"{files[0]}: rotated DEM rasters are not supported")
    x0, y1 = min(ds.transform.c for ds in dss), max(ds.transform.f for ds in dss)
    cols, rows = 0, 0
    for ds, f in zip(dss, files, strict=True):
        t = ds.transform
        if not (ds.crs == dss[0].crs or same_crs(ds.crs.to_wkt(), dss[0].crs.to_wkt())):
            raise InputError(f"{f}: CRS {ds.crs} differs from {files[0]}'s {dss[0].crs}")
        if abs(t.a / t0.a - 1) > 1e-6 or abs(t.e / t0.e - 1) > 1e-6 or t.b or t.d:
            raise InputError(f"{f}: pixel size {t.a:.9g} x {-t.e:.9g} differs from {files[0]}'s "
                             f"{t0.a:.9g} x {-t0.e:.9g}; resample the tiles to one grid")  # fmt: skip
        c, r = (t.c - x0) / t0.a, (t.f - y1) / t0.e
        if abs(c - round(c)) > 1e-3 or abs(r - round(r)) > 1e-3:
            raise InputError(f"{f}: its pixels are not aligned with {files[0]}'s (offset by "
                             f"{c - round(c):+.3f}, {r - round(r):+.3f} pixels)")  # fmt: skip
        cols, rows = max(cols, round(c) + ds.width), max(rows, round(r) + ds.height)
    return (t0.a, 0.0, x0, 0.0, t0.e, y1), rows, cols


def _aoi_window(tr, rows, cols, bounds, bounds_crs, crs_wkt, pad, where):
    if bounds is None:
        return 0, 0, rows, cols
    b = tuple(float(v) for v in bounds)
    if bounds_crs is not None:
        b = transformer(bounds_crs, crs_wkt).transform_bounds(*b, densify_pts=21)
    cs, rs = affine(affine_inv(tr), [b[0], b[2], b[0], b[2]], [b[1], b[1], b[3], b[3]])
    c0, c1 = max(int(np.floor(np.min(cs))) - pad, 0), min(int(np.ceil(np.max(cs))) + pad, cols)
    r0, r1 = max(int(np.floor(np.min(rs))) - pad, 0), min(int(np.ceil(np.max(rs))) + pad, rows)
    if c1 - c0 < 2 or r1 - r0 < 2:
        shown = ", ".join(f"{float(v):.1f}" for v in bounds)
        raise InputError(f"{where}: the area of interest ({shown}) does not overlap the DEM")
    return r0, c0, r1 - r0, c1 - c0


def _read_part(ds, f, tr, win) -> tuple[np.ndarray, tuple, int]:
    """The part of ``ds`` inside the mosaic window ``win``: (values with NaN for nodata, its
    slice of the window, cells at a known nodata value when the file declares none)."""
    from rasterio.windows import Window

    r0, c0, h, w = win
    dc, dr = round((ds.transform.c - tr[2]) / tr[0]), round((ds.transform.f - tr[5]) / tr[4])
    a0, a1 = max(r0, dr), min(r0 + h, dr + ds.height)
    b0, b1 = max(c0, dc), min(c0 + w, dc + ds.width)
    if a1 <= a0 or b1 <= b0:
        return None, None, 0
    try:
        z = ds.read(1, window=Window(b0 - dc, a0 - dr, b1 - b0, a1 - a0), masked=True)
    except Exception as e:  # rasterio/GDAL read errors: a truncated or corrupt file, a VRT's lost tile
        why = e.__cause__ or e.__context__ or e
        raise InputError(f"{f}: cannot read the DEM's heights (truncated or corrupt? {why})") from None
    z = z.astype(np.float64).filled(np.nan)
    known = 0
    if ds.nodata is None:
        hole = np.isin(z, KNOWN_NODATA)
        known = int(hole.sum())
        z[hole] = np.nan
    return z, (slice(a0 - r0, a1 - r0), slice(b0 - c0, b1 - c0)), known


def read_dem(path, *, bounds=None, bounds_crs=None, pad: int = 1) -> DemGrid:
    """Band 1 of one DEM raster, or the mosaic of several on one grid (files, a folder, a GDAL
    VRT; tiles meeting at a 1 degree boundary share the posts there), windowed to ``bounds``
    (xmin, ymin, xmax, ymax in ``bounds_crs``, default the rasters' CRS) plus ``pad`` pixels.

    Holes become NaN: the file's nodata value; without one, the products' known values
    (:data:`KNOWN_NODATA`); and any height outside :data:`PLAUSIBLE_M` (logged with a count)."""
    import contextlib

    files = dem_files(path)
    where = str(files[0]) if len(files) == 1 else f"{files[0].parent} ({len(files)} DEM files)"
    with contextlib.ExitStack() as stack:
        dss = []
        for f in files:
            dss.append(_open(f))
            stack.callback(dss[-1].close)
        tr, rows, cols = _grid_of(dss, files)
        crs_wkt = dss[0].crs.to_wkt()
        win = _aoi_window(tr, rows, cols, bounds, bounds_crs, crs_wkt, pad, where)
        z = np.full(win[2:], np.nan)
        n_known = 0
        for ds, f in zip(dss, files, strict=True):
            part, sl, known = _read_part(ds, f, tr, win)
            if part is not None:
                z[sl] = np.where(np.isnan(z[sl]), part, z[sl])  # the first tile wins in overlaps
                n_known += known
        nodata = dss[0].nodata
        raster_type = sorted({ds.tags().get("AREA_OR_POINT", "Area") for ds in dss})
        sources = sorted({str(Path(s).resolve()) for ds in dss for s in ds.files})
    if n_known:
        log.warning("%s: no nodata value declared; %d cells at a known nodata value (%s) are holes",
                    where, n_known, ", ".join(f"{v:g}" for v in KNOWN_NODATA))  # fmt: skip
    bad = np.isfinite(z) & ((z < PLAUSIBLE_M[0]) | (z > PLAUSIBLE_M[1]))
    if bad.any():
        log.warning("%s: %d heights outside the plausible range %g..%g m are holes (nodata)",
                    where, int(bad.sum()), *PLAUSIBLE_M)  # fmt: skip
        z[bad] = np.nan
    r0, c0 = win[0], win[1]
    wtr = (tr[0], 0.0, tr[2] + c0 * tr[0], 0.0, tr[4], tr[5] + r0 * tr[4])
    return DemGrid(z=z, transform=wtr, crs_wkt=crs_wkt, path=str(files[0]) if len(files) == 1 else where,
                   window=tuple(int(v) for v in win), nodata=nodata,
                   vertical_datum=dem_vertical_datum(files), files=[str(f) for f in files],
                   sources=sources, n_known_nodata=n_known, n_implausible=int(bad.sum()),
                   raster_type=raster_type)  # fmt: skip


def dem_vertical_datum(paths) -> str | None:
    """The vertical datum the DEM files declare (:func:`.datums.product_vertical_datum`), one
    for all of them; None when they do not say."""
    files = dem_files(paths)
    datums = {product_vertical_datum(f) for f in files}
    if len(datums) > 1:
        raise InputError(f"{files[0].parent}: the DEM files declare different vertical datums "
                         f"({', '.join(sorted(str(d) for d in datums))})")  # fmt: skip
    return datums.pop()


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
        t = transformer(self.frame.crs, self.crs_wkt)
        sx, sy = t.transform(np.asarray(x, np.float64) + self.frame.shift[0],
                             np.asarray(y, np.float64) + self.frame.shift[1])  # fmt: skip
        c, r = affine(affine_inv(self.transform), sx, sy)
        return np.asarray(r) - 0.5, np.asarray(c) - 0.5

    def height(self, x, y) -> np.ndarray:
        """World z of the DEM surface at world (x, y), NaN outside or at nodata."""
        r, c = self._rc(x, y)
        return bilinear(self.z, r, c)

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
    t = transformer(dem.crs_wkt, frame.crs)
    X, Y = t.transform(sx, sy)
    src = CRS.from_user_input(dem.crs_wkt)
    if src.is_geographic:
        lon, lat = sx, sy
    else:
        lon, lat = transformer(dem.crs_wkt, "EPSG:4326").transform(sx, sy)
    ok = np.isfinite(dem.z)
    dz = np.zeros_like(dem.z)
    if vshift.method != "none" and ok.any():
        dz[ok] = vshift.delta(np.asarray(lon)[ok], np.asarray(lat)[ok], dem.z[ok])
    z = dem.z + dz - frame.shift[2]
    return DemSurface(np.asarray(X) - frame.shift[0], np.asarray(Y) - frame.shift[1], z,
                      dem.transform, dem.crs_wkt, frame)  # fmt: skip



def dem_info(path) -> dict:
    """What a DEM raster's header says: CRS, size, resolution, nodata, bounds, dtype, raster
    type (PixelIsArea / PixelIsPoint) and the declared vertical datum."""
    (p,) = dem_files(path)
    ds = _open(p)
    with ds:
        info = {"path": str(p), "crs": ds.crs.to_string(), "size": [ds.height, ds.width],
                "res": list(ds.res), "nodata": ds.nodata, "bounds": list(ds.bounds),
                "dtype": ds.dtypes[0], "raster_type": ds.tags().get("AREA_OR_POINT", "Area")}  # fmt: skip
        _read_part(ds, p, tuple(ds.transform)[:6], (0, 0, 1, ds.width))  # truncated? the first
        _read_part(ds, p, tuple(ds.transform)[:6], (ds.height - 1, 0, 1, ds.width))  # and last row
    info["vertical_datum"] = dem_vertical_datum(p)
    return info
