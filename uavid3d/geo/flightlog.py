"""The one flight-record reader: a flight-log CSV (the synthetic world's and the usual DJI-style
export) or DJI's per-frame ``.SRT`` video telemetry (docs/conventions.md, "Flight records"), as
arrays under canonical names."""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["COLUMNS", "read_flight_log", "read_dji_srt", "is_srt"]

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
    if is_srt(path):
        return read_dji_srt(path, complete=complete)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read the flight log ({getattr(e, 'strerror', None) or e})") from None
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


def is_srt(path) -> bool:
    """Whether ``path`` is a DJI subtitle telemetry file (``.SRT``, any case)."""
    return Path(path).suffix.lower() == ".srt"


_TIME = re.compile(r"(\d+):(\d\d):(\d\d)[,.](\d{1,3})\s*-->")
_PAIR = re.compile(r"([A-Za-z_]+)\s*:\s*(-?\d+(?:\.\d+)?)")
_GPS = re.compile(r"GPS\s*\(\s*(-?[\d.]+)\s*,\s*(-?[\d.]+)\s*(?:,\s*(-?[\d.]+)(M?))?\s*\)")
_BARO = re.compile(r"BAROMETER\s*:\s*(-?[\d.]+)")
# SRT key (lower case) -> canonical name; "longtitude" is how some DJI firmware spells it.
_SRT_KEYS = {"framecnt": "frame", "latitude": "lat", "longitude": "lon", "longtitude": "lon",
             "abs_alt": "alt", "altitude": "alt", "rel_alt": "rel_alt"}  # fmt: skip
_SRT_NAMES = {"lat": "latitude", "lon": "longitude", "alt": "abs_alt"}


def read_dji_srt(path, *, complete: bool = False) -> dict[str, np.ndarray]:
    """A DJI ``.SRT`` telemetry file: one subtitle per video frame (newer drones: ``FrameCnt``,
    ``[latitude: ..] [longitude: ..] [rel_alt: .. abs_alt: ..]``; older: ``GPS(lon, lat, altM)
    BAROMETER:rel``, one subtitle per second). Returns ``frame`` (0-based video frame:
    ``FrameCnt - 1``, where written), ``time`` (subtitle start, seconds from the video start), ``lat``,
    ``lon``, ``alt`` (``abs_alt``, in the datum the recipe states), ``rel_alt`` where given, and
    ``geographic``. With ``complete`` a record without a position or an absolute altitude is
    refused, naming its subtitle."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig", errors="strict")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read the SRT flight record ({getattr(e, 'strerror', None) or e})") from None
    rows = [r for r in (_srt_block(b) for b in re.split(r"\n\s*\n", text.replace("\r\n", "\n").strip())) if r]
    if not rows:
        raise InputError(f"{path}: no DJI telemetry subtitles (number, 'HH:MM:SS,mmm --> ...', "
                         f"[latitude: ..] [longitude: ..] ...) in the SRT file")  # fmt: skip
    out = {k: np.array([r.get(k, np.nan) for r in rows], np.float64)
           for k in ("frame", "time", "lat", "lon", "alt", "rel_alt") if any(k in r for r in rows)}  # fmt: skip
    for key in ("lat", "lon") + (("alt",) if complete else ()):
        bad = np.flatnonzero(np.isnan(out.get(key, np.full(len(rows), np.nan))))
        if len(bad):
            raise InputError(f"{path}: subtitle {int(rows[bad[0]]['number'])} has no {_SRT_NAMES[key]} value")
    if "frame" in out and np.any(np.diff(out["frame"]) <= 0):
        raise InputError(f"{path}: FrameCnt does not increase from subtitle to subtitle")
    out["geographic"] = np.array(True)
    return out


def _srt_block(block: str) -> dict | None:
    lines = block.strip().splitlines()
    if len(lines) < 2 or not lines[0].strip().isdigit():
        return None
    m = _TIME.search(lines[1])
    if not m:
        return None
    h, mi, sec, ms = m.groups()
    row = {"number": float(lines[0]), "time": int(h) * 3600 + int(mi) * 60 + int(sec) + int(ms.ljust(3, "0")) / 1000}
    body = re.sub(r"<[^>]+>", " ", "\n".join(lines[2:]))
    for k, v in _PAIR.findall(body):
        name = _SRT_KEYS.get(k.lower())
        if name is not None and name not in row:
            row[name] = float(v)
    g = _GPS.search(body)
    if g and "lat" not in row:
        row["lon"], row["lat"] = float(g.group(1)), float(g.group(2))
        if g.group(3) is not None and g.group(4):
            row["alt"] = float(g.group(3))
    b = _BARO.search(body)
    if b and "rel_alt" not in row:
        row["rel_alt"] = float(b.group(1))
    if "frame" in row:
        row["frame"] -= 1  # FrameCnt counts from 1
    return row
