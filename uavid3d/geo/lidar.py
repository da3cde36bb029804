"""The one LAS/LAZ reader (laspy; LAZ through lazrs): read in chunks and cropped while reading,
so tiles of hundreds of millions of points never fill the memory; the CRS comes from the file's
header when the points are reprojected."""

from __future__ import annotations

import logging
import os
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..errors import InputError
from .crs import WorldFrame, transformer

__all__ = ["GROUND", "LIDAR_EXTENSIONS", "lidar_files", "lidar_crs", "check_lidar_file", "tiles_crs",
           "vertical_datum_of", "lidar_bounds", "read_lidar", "read_lidar_ground"]  # fmt: skip
LIDAR_EXTENSIONS = (".las", ".laz")

# ``classes=GROUND``: ASPRS class 2, or every point of a chunk where none is classified ground.
GROUND = "ground"


class _DropErrors(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno < logging.ERROR


_DROP, _QUIET_LOCK, _quiet_depth = _DropErrors(), threading.Lock(), 0


@contextmanager
def _laspy_errors_silenced():
    """While our readers run, laspy's own ERROR records (``IoError: failed to fill whole
    buffer`` logged as it gives up on a truncated LAZ) are dropped: the exception that follows
    becomes our one :class:`InputError` line, and a host that shows the root logger (or
    pytest's log capture) would print laspy's line beside it. Warnings still pass."""
    global _quiet_depth
    import laspy  # noqa: F401  (its loggers exist once it is imported)

    loggers = [logging.getLogger(n) for n in sorted(logging.root.manager.loggerDict)
               if n == "laspy" or n.startswith("laspy.")]  # fmt: skip
    with _QUIET_LOCK:
        _quiet_depth += 1
        if _quiet_depth == 1:
            for lg in loggers:
                lg.addFilter(_DROP)
    try:
        yield
    finally:
        with _QUIET_LOCK:
            _quiet_depth -= 1
            if _quiet_depth == 0:
                for lg in loggers:
                    lg.removeFilter(_DROP)


def _paths(paths) -> list:
    return lidar_files(paths)


def lidar_files(paths) -> list[Path]:
    """LAS/LAZ files of a path, a folder (its ``*.las`` / ``*.laz``, as states publish their
    tiles) or a list of them, in order; a missing path is kept (the reader names it)."""
    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    out: list[Path] = []
    for it in items:
        p = Path(it)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in LIDAR_EXTENSIONS and q.is_file())
            if not found:
                raise InputError(f"{p}: no LAS/LAZ files in the folder")
            out += found
        else:
            out.append(p)
    return out


def check_lidar_file(path) -> None:
    """Open a LAS/LAZ file enough to find truncation before any work: the header, the point
    count against the file size (LAS) and the last compressed chunk (LAZ, decompressed).
    :class:`InputError` naming the file and the problem."""
    import laspy

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: LiDAR file not found" + (" (a folder)" if path.is_dir() else ""))
    try:
        with _laspy_errors_silenced(), laspy.open(str(path)) as f:
            h = f.header
            n = int(h.point_count)
            if not h.are_points_compressed:
                need = int(h.offset_to_point_data) + n * int(h.point_format.size)
                size = path.stat().st_size
                if size < need:
                    raise InputError(f"{path}: truncated LAS file: {size} bytes, the header's {n} "
                                     f"points need {need}")  # fmt: skip
            elif n:
                f.seek(n - 1)
                if len(f.read_points(1)) != 1:
                    raise InputError(f"{path}: truncated LAZ file: the last point cannot be read")
    except InputError:
        raise
    except Exception as e:  # laspy, lazrs (a RuntimeError), OSError
        raise InputError(f"{path}: not a readable LAS/LAZ file, or truncated ({type(e).__name__}: {e})") from None


def tiles_crs(paths, declared=None, *, where: str = "georef.lidar.crs", problems: list | None = None):
    """The one CRS of a set of LiDAR tiles: ``declared`` (anything pyproj reads) when given,
    else the tiles' own (their header VLRs). A tile whose CRS disagrees with the others (or
    with ``declared``) is an :class:`InputError` naming it (with ``problems``, each is added to
    that list instead); None when no tile has one and nothing is declared."""
    from .crs import parse_crs, same_crs

    want = parse_crs(str(declared), where) if declared is not None else None
    first = first_path = None
    for p in _paths(paths):
        try:
            crs = lidar_crs(p)
            ref = want if want is not None else first
            if crs is not None and ref is not None and not (same_crs(crs, ref) and _same_vertical(crs, ref)):
                other = where if want is not None else f"the first tile ({first_path.name})"
                raise InputError(f"{p}: LAS CRS is {crs.name}, {other} says {ref.name}")
        except InputError as e:
            if problems is None:
                raise
            problems.append(str(e))
            continue
        if first is None and crs is not None:
            first, first_path = crs, p
    return want if want is not None else first


def _same_vertical(a, b) -> bool:
    va, vb = vertical_datum_of(a), vertical_datum_of(b)
    return va is None or vb is None or va == vb


def vertical_datum_of(crs) -> str | None:
    """The vertical datum of a compound CRS (``ETRS89 / UTM 32N + DHHN2016 height`` ->
    ``DHHN2016``), None for a horizontal one."""
    from .datums import normalize_datum

    if crs is None or not getattr(crs, "is_compound", False):
        return None
    for sub in crs.sub_crs_list:
        if sub.is_vertical:
            return normalize_datum(sub.name.replace(" height", ""))
    return None


def lidar_crs(path: str | Path):
    """The CRS of a LAS/LAZ file from its header VLRs (None if it has none). Raises
    :class:`InputError` naming the file when it is not a readable LAS/LAZ."""
    import laspy

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: LiDAR file not found")
    try:
        with _laspy_errors_silenced(), laspy.open(str(path)) as f:
            return _header_crs(f.header)
    except Exception as e:  # laspy, lazrs (a RuntimeError), OSError
        raise InputError(f"{path}: not a readable LAS/LAZ file ({type(e).__name__}: {e})") from None


def _header_crs(header):
    try:
        return header.parse_crs()
    except Exception:  # a malformed CRS VLR: treat as absent, the caller must say
        return None


def lidar_bounds(paths, *, to_crs=None, las_crs=None) -> tuple[np.ndarray, np.ndarray]:
    """(min xyz, max xyz) over the headers of LAS/LAZ files, in their own CRS, or with
    ``to_crs`` the box of their corners reprojected (from ``las_crs`` or the headers' CRS)."""
    import laspy

    mins, maxs = [], []
    for p in _paths(paths):
        try:
            with _laspy_errors_silenced(), laspy.open(str(p)) as f:
                lo, hi = np.asarray(f.header.mins, np.float64), np.asarray(f.header.maxs, np.float64)
                t = None if to_crs is None else _to_world(p, f.header, las_crs, to_crs)
        except InputError:
            raise
        except Exception as e:  # laspy, lazrs, OSError
            raise InputError(f"{p}: not a readable LAS/LAZ file ({type(e).__name__}: {e})") from None
        if t is not None:
            x, y = t.transform(np.array([lo[0], hi[0], lo[0], hi[0]]), np.array([lo[1], lo[1], hi[1], hi[1]]))
            lo[:2], hi[:2] = (np.min(x), np.min(y)), (np.max(x), np.max(y))
        mins.append(lo)
        maxs.append(hi)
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
            with _laspy_errors_silenced(), laspy.open(str(p)) as f:
                t = None if to_crs is None else _to_world(p, f.header, las_crs, to_crs)
                if t is None and bbox is not None and _outside(f.header, shift, bbox):
                    continue
                for ch in f.chunk_iterator(chunk):
                    xyz, c = _chunk_points(ch, shift, bbox, classes, height_offset, t, max_points, rng)
                    pts.append(xyz)
                    cls.append(c)
        except InputError:
            raise
        except Exception as e:  # laspy, lazrs (a RuntimeError on a truncated LAZ), OSError
            raise InputError(f"{p}: not a readable LAS/LAZ file ({type(e).__name__}: {e})") from None
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, np.uint8)
    xyz, c = np.concatenate(pts), np.concatenate(cls)
    if max_points is not None and len(xyz) > max_points:
        sel = rng.choice(len(xyz), max_points, replace=False)
        xyz, c = xyz[sel], c[sel]
    return xyz, c


def _to_world(p, header, las_crs, to_crs):
    """The horizontal transformer from the file's CRS (``las_crs`` or its header's; the
    horizontal part of a compound one) to ``to_crs``; None when they are the same."""
    from pyproj import CRS

    from .crs import same_crs

    crs = las_crs or _header_crs(header)
    if crs is None:
        raise InputError(f"{p}: LAS file has no CRS; pass its CRS")
    crs = crs if isinstance(crs, CRS) else CRS.from_user_input(str(crs))
    if same_crs(crs, to_crs):
        return None
    horizontal = crs.sub_crs_list[0] if crs.is_compound else crs
    try:
        t = transformer(horizontal.to_wkt(), to_crs)
    except Exception as e:  # pyproj ProjError / CRSError
        raise InputError(f"{p}: no transformation from {horizontal.name} to {to_crs} ({e})") from None
    return t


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
