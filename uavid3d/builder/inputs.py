"""Opening a recipe's inputs before any work: folders, image headers and sizes, videos, LAS
headers (CRS), the GCP file's CRS line, flight logs, GDEM files, masks, label folders. Every
problem is reported naming the file."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geo.crs import same_crs
from .common import IMAGE_EXTENSIONS, RecipeError, image_size, list_images
from .recipe import Recipe, Sequence

__all__ = ["check_inputs", "require_inputs", "check_workdir"]


def _check_sequence(r: Recipe, i: int, s: Sequence, problems: list[str]) -> None:
    key = f"{r.name}: sequences[{i}] ({s.name})"
    if s.images is not None:
        folder = r.resolve(s.images)
        if not folder.is_dir():
            problems.append(f"{folder}: sequence folder not found ({key}.images)")
            return
        files = list_images(folder)
        if not files:
            problems.append(f"{folder}: no images ({', '.join(IMAGE_EXTENSIONS)}) in the sequence folder ({key})")
            return
        try:
            first = image_size(files[0])
        except RecipeError as e:
            problems.append(str(e))
            return
        for f in files[1:]:
            try:
                size = image_size(f)
            except RecipeError as e:
                problems.append(str(e))
                return
            if size != first:
                problems.append(
                    f"{f}: image is {size[0]}x{size[1]}, the first image of sequence {s.name} "
                    f"({files[0].name}) is {first[0]}x{first[1]}; a sequence needs one image size"
                )
                return
        if r.seq_value(s, "sample_fps") is not None and r.seq_value(s, "source_fps") is None:
            problems.append(f"{key}: 'sample_fps' needs 'source_fps' for an image folder (or use 'step')")
    else:
        path = r.resolve(s.video)
        if not path.is_file():
            problems.append(f"{path}: video file not found ({key}.video)")
            return
        import cv2

        cap = cv2.VideoCapture(str(path))
        ok = cap.isOpened() and cap.grab()
        cap.release()
        if not ok:
            problems.append(f"{path}: OpenCV cannot read this video ({key}.video)")


def _check_labels(r: Recipe, i: int, s: Sequence, problems: list[str]) -> None:
    """A label folder the recipe names exists and holds PNGs (the default Labels/ folder is
    used only where it exists)."""
    d = r.labels_dir(s)
    if s.labels in (None, "none") or d is None:
        return
    if not d.is_dir():
        problems.append(f"{d}: label folder not found ({r.name}: sequences[{i}].labels)")
    elif not any(d.glob("*.png")):
        problems.append(f"{d}: no label PNGs in the label folder ({r.name}: sequences[{i}].labels)")


def _check_lidar(r: Recipe, problems: list[str]) -> None:
    """Every tile opened enough to find truncation; one CRS for all of them (the declared
    ``georef.lidar.crs`` or the tiles' own), which pyproj can take to ``location.crs``; its
    vertical part agreeing with the stated datum."""
    from ..geo.crs import transformer
    from ..geo.datums import normalize_datum
    from ..geo.lidar import check_lidar_file, lidar_bounds, tiles_crs, vertical_datum_of

    lid = r.georef.lidar
    files = r.resolve_glob(lid.files)
    good = []
    for p in files:
        try:
            check_lidar_file(p)
            good.append(p)
        except InputError as e:
            problems.append(f"{e} (georef.lidar.files in {r.name})")
    try:
        crs = tiles_crs(good, lid.crs, where=f"georef.lidar.crs in {r.name}", problems=problems)
    except InputError as e:  # the declared CRS itself
        problems.append(str(e))
        return
    if crs is None:
        if good:
            problems.append(f"{good[0]}: LAS file has no CRS VLR; set 'georef.lidar.crs' in {r.name}")
        return
    if not same_crs(crs, r.location.crs):
        try:
            lo, hi = lidar_bounds(good[:1])
            t = transformer(crs.sub_crs_list[0] if crs.is_compound else crs, r.location.crs)
            ok = np.all(np.isfinite(t.transform((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2)))
            bad = None if ok else "no finite result"
        except Exception as e:  # pyproj ProjError / CRSError
            bad = f"{type(e).__name__}: {e}"
        if bad:
            problems.append(f"{good[0]}: pyproj cannot take the LiDAR's {crs.name} to {r.location.crs} ({bad})")
    vd = vertical_datum_of(crs)
    stated = lid.vertical_datum
    if vd and stated and normalize_datum(stated) != vd:
        problems.append(f"{good[0]}: the LiDAR's CRS gives {vd} heights, georef.lidar.vertical_datum "
                        f"in {r.name} says {stated}")  # fmt: skip
    elif vd and not stated and vd != normalize_datum(r.location.vertical_datum) and not lid.height_offset_m:
        problems.append(f"{good[0]}: the LiDAR's heights are {vd} (its CRS), the scene's "
                        f"{r.location.vertical_datum}; set georef.lidar.vertical_datum and "
                        f"height_offset_m in {r.name}")  # fmt: skip


def check_inputs(r: Recipe) -> list[str]:
    """Open every input the recipe names, cheaply (headers only). Returns the problems, each
    naming the file; empty when the recipe can be built."""
    problems: list[str] = []
    if r.inputs_dir is None or not r.inputs_dir.is_dir():
        return [f"{r.inputs_dir}: inputs folder not found ({r.name}: 'inputs' or --inputs)"]
    for i, s in enumerate(r.sequences):
        _check_sequence(r, i, s, problems)
        _check_labels(r, i, s, problems)
    g = r.georef
    if g.lidar is not None:
        _check_lidar(r, problems)
    if g.gcp is not None:
        from ..geo.gcp import read_gcp_file

        try:
            gcps = read_gcp_file(r.resolve(g.gcp.file))
            if not same_crs(gcps.crs, r.location.crs):
                problems.append(
                    f"{r.resolve(g.gcp.file)}: line 1: GCP CRS is {gcps.crs.name}, the scene's "
                    f"CRS is {r.location.crs} (location.crs in {r.name})"
                )
        except InputError as e:
            problems.append(str(e))
    if g.flightlog is not None:
        for s in r.sequences:
            p = r.resolve(g.flightlog.files.format(sequence=s.name))
            if not p.is_file():
                problems.append(f"{p}: flight log not found (georef.flightlog.files in {r.name})")
                continue
            from ..geo.flightlog import read_flight_log

            try:
                read_flight_log(p, complete=True)
            except InputError as e:
                problems.append(f"{e} (georef.flightlog.files in {r.name})")
    if r.gdem is not None:
        from ..geo.dem import dem_info

        for p in r.resolve_glob(r.gdem.files):
            if not p.is_file():
                problems.append(f"{p}: GDEM file not found (gdem.files in {r.name})")
                continue
            try:
                dem_info(p)
            except InputError as e:
                problems.append(f"{e} (gdem.files in {r.name})")
    if r.masks is not None:
        for s in r.sequences:
            p = r.resolve(r.masks.format(sequence=s.name))
            if not p.is_dir():
                problems.append(f"{p}: mask folder not found (masks in {r.name})")
    return problems


def require_inputs(r: Recipe) -> None:
    """:func:`check_inputs`, raising the first problem (with a count of the others)."""
    problems = check_inputs(r)
    if problems:
        more = f" (and {len(problems) - 1} more problems: uavid3d recipes check {r.name})" if len(problems) > 1 else ""
        raise RecipeError(problems[0] + more)


def check_workdir(workdir) -> None:
    """The work folder can be created and written (a read-only file system, a file in its
    place, no permission): :class:`InputError` naming it, before any work."""
    import os
    import tempfile
    from pathlib import Path

    wd = Path(workdir)
    if wd.exists() and not wd.is_dir():
        raise InputError(f"{wd}: --workdir names an existing file, not a folder")
    try:
        wd.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".write-test-", dir=wd)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise InputError(f"{wd}: cannot write the work folder ({e.strerror or e})") from None
