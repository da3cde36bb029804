"""Altitude Sync (paper, "Pre-flight Setup") and heights above the DEM ground."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .crs import transformer
from .dem import DemSurface

__all__ = ["altitude_sync", "agl_from_absolute", "flight_log_heights"]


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


def flight_log_heights(log: dict, surface: DemSurface, *, takeoff_row: int = 0,
                       takeoff_agl: float = 0.0, method: str = "nearest") -> dict:  # fmt: skip
    """Altitude Sync of a relative (barometric) flight log (from
    :func:`~uavid3d.geo.flightlog.read_flight_log`) on the DEM and the AGL of every record.

    The take-off record (``takeoff_row``, at ``takeoff_agl`` above ground: 0 on the ground)
    fixes ``shift = ground(take-off) + takeoff_agl - rel_alt(take-off)``; then absolute world
    z = rel_alt + shift and AGL = z - DEM below the record's position. Returns a dict with
    ``x, y, z, agl`` arrays (world frame) and ``shift``."""
    need = ("lat", "lon", "rel_alt")
    if any(k not in log for k in need):
        raise InputError(f"the flight log needs the columns {need} (rel_alt_m: relative altitude)")
    fr = surface.frame
    t = transformer("EPSG:4326", fr.crs)
    X, Y = t.transform(np.asarray(log["lon"]), np.asarray(log["lat"]))
    x = np.asarray(X) - fr.shift[0]
    y = np.asarray(Y) - fr.shift[1]
    rel = np.asarray(log["rel_alt"], np.float64)
    shift = altitude_sync(rel[takeoff_row], (x[takeoff_row], y[takeoff_row]), surface,
                          ref_agl=takeoff_agl, method=method)  # fmt: skip
    z = rel + shift
    return {"x": x, "y": y, "z": z, "agl": z - surface.height(x, y), "shift": shift,
            "image": list(log.get("image", []))}  # fmt: skip

