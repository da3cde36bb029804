"""The one flight-record reader: a flight-log CSV (the synthetic world's and the usual DJI-style
export) as arrays under canonical names."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["COLUMNS", "read_flight_log"]

# Canonical name -> accepted header spellings (case-insensitive), first match wins.
COLUMNS = {
    "frame": ("frame", "frame_index", "index", "frame_id", "idx"),
    "time": ("time", "time_s", "t", "timestamp", "seconds"),
    "lat": ("lat", "latitude", "lat_deg"),
    "lon": ("lon", "lng", "long", "longitude", "lon_deg"),
    "alt": ("alt", "altitude", "alt_m", "abs_alt_m", "abs_alt", "height", "h", "height_m", "elevation",
            "ellipsoidal_height_m", "altitude_m", "alt_ellipsoid", "gps_alt_m"),
    "rel_alt": ("rel_alt_m", "rel_alt", "relative_altitude_m", "relative_altitude"),
    "x": ("x", "easting", "e", "x_m"),
    "y": ("y", "northing", "n", "y_m"),
    "z": ("z", "z_m", "up"),
}
IMAGE_COLUMNS = ("image", "image_name", "filename", "file")


def read_flight_log(path: str | Path, *, complete: bool = False) -> dict[str, np.ndarray]:
    """A flight-log CSV: per row an image name, a frame index and/or a time, and lat/lon/alt
    (or x/y/z), optionally the relative (barometric) altitude ``rel_alt``. Column names are
    matched case-insensitively against :data:`COLUMNS`; lines starting with ``#`` are comments;
    rows without an image (e.g. the take-off record) are kept (``image`` ""), an empty number
    is NaN; with ``complete`` an empty number in any column but ``rel_alt`` is refused (the
    builder's alignment uses every row). Returns arrays under the canonical names, ``image`` (str) and ``geographic``
    (whether the positions are lat/lon/alt)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(f"{path}: cannot read the flight log ({e.strerror})") from None
    table = _table(path, text)
    header = [h.strip().lower() for h in table.columns]
    cols = {}
    for key, names in COLUMNS.items():
        for nm in names:
            if nm in header:
                cols[key] = header.index(nm)
                break
    has_geo = {"lat", "lon", "alt"} <= cols.keys()
    has_xyz = {"x", "y", "z"} <= cols.keys()
    img_col = next((header.index(n) for n in IMAGE_COLUMNS if n in header), None)
    if not (has_geo or has_xyz) or not ({"frame", "time"} & cols.keys() or img_col is not None):
        raise InputError(
            f"{path}: flight log needs an image, frame or time column and lat/lon/alt (or x/y/z) "
            f"columns; header is {list(table.columns)}"
        )
    out = {}
    if img_col is not None:
        out["image"] = np.array([v.strip() for v in table.iloc[:, img_col]])
    try:
        for key, c in cols.items():
            # float() per value, as Python reads numbers: pandas' own parser may round the last bit.
            out[key] = np.array([float(v) if v.strip() else np.nan for v in table.iloc[:, c]])
    except ValueError as e:
        raise InputError(f"{path}: flight log has a non-numeric or missing value ({e})") from None
    for key, c in cols.items():
        missing = np.flatnonzero(np.isnan(out[key]))
        if complete and key != "rel_alt" and len(missing):
            raise InputError(f"{path}: flight log has a non-numeric or missing value (column "
                             f"{table.columns[c]!r}, data row {missing[0] + 1})")  # fmt: skip
    out["geographic"] = np.array(has_geo)
    return out


def _table(path, text):
    """The CSV as strings (pandas tokenises; comment lines and blank lines dropped first, since
    pandas' ``comment`` would also cut a ``#`` inside a value)."""
    import pandas as pd

    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    if len(lines) < 2:
        raise InputError(f"{path}: flight log has no data rows")
    try:
        return pd.read_csv(io.StringIO("\n".join(lines)), dtype=str, keep_default_na=False,
                           index_col=False).fillna("")  # fmt: skip
    except (pd.errors.ParserError, ValueError) as e:
        raise InputError(f"{path}: flight log is not a readable CSV ({e})") from None
