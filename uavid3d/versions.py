"""Versions of uavid3d and the libraries it runs on: one helper for every record that carries
them (``uavid3d --version``, build stage records, GDEM tile indexes, MVS and evaluation records).
Each caller names the distributions whose output lands in its files, so a record changes only
when a library that matters to it changes."""

from __future__ import annotations

import platform
from collections.abc import Iterable
from importlib import metadata

from . import __version__

# What `uavid3d --version` and evaluation records list.
RUNTIME = ("numpy", "pycolmap", "open3d-cpu", "open3d", "rasterio", "pyproj", "laspy",
           "opencv-python-headless", "cloth-simulation-filter", "h5py", "pandas",
           "dask", "distributed", "matplotlib", "torch")  # fmt: skip


def versions(dists: Iterable[str] = RUNTIME, *, runtime: bool = True) -> dict[str, str]:
    """``{name: version}`` for the installed ones of ``dists`` (missing ones are left out).
    With ``runtime`` (the default) uavid3d, Python, GDAL and PROJ come too, like
    ``rio --show-versions``; without it only ``dists``, in their order."""
    out = {"uavid3d": __version__, "python": platform.python_version()} if runtime else {}
    for dist in dists:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    if runtime:
        try:
            import pyproj
            import rasterio

            out["gdal"] = rasterio.__gdal_version__
            out["proj"] = pyproj.proj_version_str
        except ImportError:
            pass
    return out
