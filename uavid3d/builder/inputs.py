"""Opening a recipe's inputs before any work: folders, image headers and sizes, videos, LAS
headers (CRS), the GCP file's CRS line, flight logs, GDEM files, masks. Every problem is
reported naming the file."""

from __future__ import annotations

from ..errors import InputError
from ..geo.crs import same_crs
from .common import IMAGE_EXTENSIONS, RecipeError, image_size, list_images
from .recipe import Recipe, Sequence

__all__ = ["check_inputs", "require_inputs"]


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


def check_inputs(r: Recipe) -> list[str]:
    """Open every input the recipe names, cheaply (headers only). Returns the problems, each
    naming the file; empty when the recipe can be built."""
    problems: list[str] = []
    if r.inputs_dir is None or not r.inputs_dir.is_dir():
        return [f"{r.inputs_dir}: inputs folder not found ({r.name}: 'inputs' or --inputs)"]
    for i, s in enumerate(r.sequences):
        _check_sequence(r, i, s, problems)
    g = r.georef
    if g.lidar is not None:
        from ..geo.lidar import lidar_crs

        for p in r.resolve_glob(g.lidar.files):
            try:
                crs = lidar_crs(p)
            except InputError as e:
                problems.append(str(e))
                continue
            want = g.lidar.crs or r.location.crs
            if crs is None and g.lidar.crs is None:
                problems.append(f"{p}: LAS file has no CRS VLR; set 'georef.lidar.crs' in {r.name}")
            elif crs is not None and not same_crs(crs, want):
                problems.append(f"{p}: LAS CRS is {crs.name}, the recipe expects {want}")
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
    if r.gdem is not None:
        for p in r.resolve_glob(r.gdem.files):
            if not p.is_file():
                problems.append(f"{p}: GDEM file not found (gdem.files in {r.name})")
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
