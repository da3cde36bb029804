"""Ground control point files (OpenDroneMap ``gcp_list.txt``: a CRS line, then ``geo_x geo_y
geo_z im_x im_y image_name [gcp_name]``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .crs import parse_crs

__all__ = ["GcpFile", "read_gcp_file"]


@dataclass
class GcpFile:
    path: Path
    crs: object  # pyproj.CRS
    rows: list[dict]  # geo (3,), uv (2,), image, name, line


def read_gcp_file(path: str | Path) -> GcpFile:
    """Parse an OpenDroneMap GCP file. Errors name the file and line."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: GCP file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read the GCP file ({e})") from None
    lines = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"{path}: empty GCP file")
    n0, first = lines[0]
    crs = parse_crs(first, f"{path}: line {n0} (the CRS line)")
    rows = []
    for n, ln in lines[1:]:
        parts = ln.split()
        if len(parts) < 6:
            raise InputError(f"{path}: line {n}: expected 'geo_x geo_y geo_z im_x im_y image_name [gcp_name]', got {ln!r}")
        try:
            geo = np.array([float(v) for v in parts[:3]])
            uv = np.array([float(v) for v in parts[3:5]])
        except ValueError:
            raise InputError(f"{path}: line {n}: coordinates must be numbers, got {ln!r}") from None
        name = parts[6] if len(parts) > 6 else f"{geo[0]:.3f},{geo[1]:.3f},{geo[2]:.3f}"
        rows.append({"geo": geo, "uv": uv, "image": parts[5], "name": name, "line": n})
    if crs.is_geographic:
        raise InputError(f"{path}: line {n0}: GCPs must be in a projected CRS, got {crs.name}")
    return GcpFile(path, crs, rows)

