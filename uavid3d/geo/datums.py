"""Vertical datums: canonical names, what a GeoTIFF declares, how DEM heights reach the scene's
datum, and the check of a DEM against reference ground heights.

``z_scene = z_dem + offset``. With equal datums nothing is done. Otherwise one of: an explicit
constant ``offset_m``; a geoid grid (GeoTIFF of the undulation N, geoid height above the WGS84
ellipsoid: ellipsoidal = orthometric + N), whose sign follows from which side is ellipsoidal; or
a pyproj transformation built with ``allow_ballpark=False``. pyproj here has no grids, so the
last one usually fails -- and that is the point: with ``allow_ballpark=True`` it would silently
return the input heights (a "ballpark" no-op), off by the 40-50 m of the geoid in Europe. We
refuse and ask for an offset or a grid instead.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .raster import affine, affine_inv, bilinear

__all__ = ["normalize_datum", "is_ellipsoidal", "product_vertical_datum", "VerticalShift",
           "resolve_vertical_shift", "DatumCheck", "check_datum"]  # fmt: skip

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
        try:
            code = int(u[5:])
        except ValueError:
            raise InputError(f"vertical datum {s!r}: 'EPSG:' must be followed by a number") from None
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

    try:
        with rasterio.open(path) as ds:
            tags = {k.lower(): v for k, v in {**ds.tags(1), **ds.tags()}.items()}
            crs = CRS.from_user_input(ds.crs.to_wkt()) if ds.crs else None
    except (rasterio.errors.RasterioError, OSError) as e:
        raise InputError(f"{path}: not a readable raster ({e})") from None
    except Exception as e:  # pyproj CRSError: a CRS pyproj cannot use
        raise InputError(f"{path}: the raster's CRS cannot be used ({type(e).__name__}: {e})") from None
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
        from ..store import sha256_file  # store pulls in OpenCV: only when a grid is recorded

        d = asdict(self)
        if self.grid_path:
            d["grid_sha256"] = sha256_file(self.grid_path)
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
        inv = affine_inv(tuple(ds.transform))
    c, r = affine(inv, lon, lat)
    v = bilinear(a, np.asarray(r) - 0.5, np.asarray(c) - 0.5)
    if not np.all(np.isfinite(v)):
        raise InputError(f"{path}: geoid grid does not cover every DEM point")
    return v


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


def check_datum(surface, ref_xyz, *, tol_m: float = 10.0, source: str = "lidar",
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
                          f"datum check against {source}: only {len(d)} of {len(ref)} reference "
                          f"points inside the DEM (at least {min_points} needed): the vertical "
                          f"datum is NOT checked")  # fmt: skip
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


