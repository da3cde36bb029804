"""DEM GeoTIFF reading (rasterio, windowed to the area of interest, nodata -> NaN) and the DEM
surface in the scene's world frame (pyproj always_xy, minus the global shift, in the scene's
vertical datum)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .crs import WorldFrame, transformer
from .datums import VerticalShift, product_vertical_datum
from .raster import affine, affine_inv, bilinear

__all__ = ["DemGrid", "read_dem", "dem_info", "DemSurface", "dem_surface"]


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
        return affine(self.transform, jj, ii)


def read_dem(path, *, bounds=None, bounds_crs=None, pad: int = 1) -> DemGrid:
    """Read band 1 of a DEM GeoTIFF, windowed to ``bounds`` (xmin, ymin, xmax, ymax in
    ``bounds_crs``, default the raster's CRS) plus ``pad`` pixels; nodata becomes NaN."""
    import rasterio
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
                t = transformer(bounds_crs, ds.crs.to_wkt())
                b = t.transform_bounds(*b, densify_pts=21)
            inv = affine_inv(tuple(ds.transform))
            cs, rs = affine(inv, [b[0], b[2], b[0], b[2]], [b[1], b[1], b[3], b[3]])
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
    """What a DEM GeoTIFF's header says: CRS, size, resolution, nodata, bounds, dtype and the
    declared vertical datum."""
    import rasterio

    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: not found")
    with rasterio.open(p) as ds:
        return {"path": str(p), "crs": ds.crs.to_string() if ds.crs else None,
                "size": [ds.height, ds.width], "res": list(ds.res), "nodata": ds.nodata,
                "bounds": list(ds.bounds), "dtype": ds.dtypes[0],
                "vertical_datum": product_vertical_datum(p)}  # fmt: skip
