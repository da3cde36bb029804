"""The one LAS/LAZ reader (laspy; LAZ through lazrs): read in chunks and cropped while reading,
so tiles of hundreds of millions of points never fill the memory; the CRS comes from the file's
header when the points are reprojected."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from .crs import WorldFrame, transformer

__all__ = ["GROUND", "lidar_crs", "lidar_bounds", "read_lidar", "read_lidar_ground"]

# ``classes=GROUND``: ASPRS class 2, or every point of a chunk where none is classified ground.
GROUND = "ground"


def _paths(paths) -> list:
    return [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)


def lidar_crs(path: str | Path):
    """The CRS of a LAS/LAZ file from its header VLRs (None if it has none). Raises
    :class:`InputError` naming the file when it is not a readable LAS/LAZ."""
    import laspy

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: LiDAR file not found")
    try:
        with laspy.open(str(path)) as f:
            return _header_crs(f.header)
    except (laspy.errors.LaspyException, OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable LAS/LAZ file ({e})") from None


def _header_crs(header):
    try:
        return header.parse_crs()
    except Exception:  # a malformed CRS VLR: treat as absent, the caller must say
        return None


def lidar_bounds(paths) -> tuple[np.ndarray, np.ndarray]:
    """(min xyz, max xyz) over the headers of LAS/LAZ files, in their own CRS."""
    import laspy

    mins, maxs = [], []
    for p in _paths(paths):
        with laspy.open(str(p)) as f:
            mins.append(f.header.mins)
            maxs.append(f.header.maxs)
    return np.min(mins, axis=0), np.max(maxs, axis=0)


def read_lidar(paths, *, shift=(0.0, 0.0, 0.0), bbox=None, classes=None, height_offset=0.0,
               to_crs=None, las_crs=None, max_points=None, seed=0, chunk=2_000_000):  # fmt: skip
    """Points (N, 3) float64 in a world frame (CRS minus ``shift``) and their classes (N,) uint8.

    Args:
        bbox: crop in the world frame while reading: (xmin, ymin, xmax, ymax) or
            (xmin, ymin, zmin, xmax, ymax, zmax), bounds included.
        classes: keep only these ASPRS classes; :data:`GROUND` for class 2 (all points of a
            chunk without any ground class).
        height_offset: metres added to z (after the shift).
        to_crs: reproject x, y from the file's CRS (its header, or ``las_crs``) to this CRS.
        max_points: random subsample (``seed``) of each chunk and of the result to this size.
    """
    import laspy

    shift = np.asarray(shift, dtype=np.float64)
    rng = np.random.default_rng(seed)
    pts, cls = [], []
    for p in _paths(paths):
        try:
            with laspy.open(str(p)) as f:
                t = None if to_crs is None else _to_world(p, f.header, las_crs, to_crs)
                if t is None and bbox is not None and _outside(f.header, shift, bbox):
                    continue
                for ch in f.chunk_iterator(chunk):
                    xyz, c = _chunk_points(ch, shift, bbox, classes, height_offset, t, max_points, rng)
                    pts.append(xyz)
                    cls.append(c)
        except InputError:
            raise
        except (laspy.errors.LaspyException, OSError, ValueError) as e:
            raise InputError(f"{p}: not a readable LAS/LAZ file ({e})") from None
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, np.uint8)
    xyz, c = np.concatenate(pts), np.concatenate(cls)
    if max_points is not None and len(xyz) > max_points:
        sel = rng.choice(len(xyz), max_points, replace=False)
        xyz, c = xyz[sel], c[sel]
    return xyz, c


def _to_world(p, header, las_crs, to_crs):
    crs = las_crs or _header_crs(header)
    if crs is None:
        raise InputError(f"{p}: LAS file has no CRS; pass its CRS")
    return transformer(crs.to_wkt() if hasattr(crs, "to_wkt") else str(crs), to_crs)


def _outside(header, shift, bbox) -> bool:
    """Whether the file's header box misses the xy crop (then the file is skipped unread)."""
    n = len(bbox) // 2
    lo, hi = header.mins[:2] - shift[:2], header.maxs[:2] - shift[:2]
    return bool(hi[0] < bbox[0] or lo[0] > bbox[n] or hi[1] < bbox[1] or lo[1] > bbox[n + 1])


def _chunk_points(ch, shift, bbox, classes, height_offset, t, max_points, rng):
    c = np.asarray(ch.classification, dtype=np.uint8)
    if classes is None:
        keep = np.ones(len(c), bool)
    elif isinstance(classes, str) and classes == GROUND:
        keep = c == 2 if np.any(c == 2) else np.ones(len(c), bool)
    else:
        keep = np.isin(c, classes)
    x = np.asarray(ch.x, dtype=np.float64)[keep]
    y = np.asarray(ch.y, dtype=np.float64)[keep]
    z = np.asarray(ch.z, dtype=np.float64)[keep]
    c = c[keep]
    if bbox is None and max_points is not None and len(x) > max_points:
        # Subsample before reprojecting: the transform is the costly part.
        sel = rng.choice(len(x), max_points, replace=False)
        x, y, z, c = x[sel], y[sel], z[sel], c[sel]
    if t is not None:
        x, y = (np.asarray(v) for v in t.transform(x, y))
    xyz = np.c_[x - shift[0], y - shift[1], z - shift[2]]
    if height_offset:
        xyz[:, 2] += height_offset
    if bbox is not None:
        n = len(bbox) // 2
        lo, hi = np.asarray(bbox[:n], np.float64), np.asarray(bbox[n:], np.float64)
        inside = np.all((xyz[:, :n] >= lo) & (xyz[:, :n] <= hi), axis=1)
        xyz, c = xyz[inside], c[inside]
        if max_points is not None and len(xyz) > max_points:
            sel = rng.choice(len(xyz), max_points, replace=False)
            xyz, c = xyz[sel], c[sel]
    return xyz, c


def read_lidar_ground(paths, frame: WorldFrame, *, max_points: int = 200_000, seed: int = 0,
                      las_crs=None) -> np.ndarray:  # fmt: skip
    """Ground points (ASPRS class 2; all points when none is classified) of LAS/LAZ files in
    world coordinates, subsampled to ``max_points``. Heights are taken to be in the scene datum
    (the scene is registered on this LiDAR)."""
    return read_lidar(paths, shift=frame.shift, classes=GROUND, to_crs=frame.crs, las_crs=las_crs,
                      max_points=max_points, seed=seed)[0]  # fmt: skip
