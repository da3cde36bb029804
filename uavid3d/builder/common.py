"""Small helpers shared by the build stages: their errors, image listing, the native-log
redirect, model statistics. (Kept free of the recipe parser, so that a stage's key does not
hash the parser and every preset table it checks against.)"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

from ..errors import InputError, UavidError

__all__ = ["BuildError", "RecipeError", "TOOLS", "IMAGE_EXTENSIONS", "list_images", "image_size", "native_log",
           "colmap_reconstruction_stats", "adjustment_options"]  # fmt: skip

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


class BuildError(UavidError):
    """A stage ran on valid inputs but could not do its work (e.g. COLMAP reconstructed
    nothing); the message says what failed and where its log is. CLI exit code 1."""


class RecipeError(InputError):
    """A recipe is malformed, or an input it names is missing or unreadable."""


# The libraries whose output lands in a stage's files (their versions are part of its key).
TOOLS = ("numpy", "pycolmap", "open3d-cpu", "open3d", "laspy", "lazrs", "opencv-python-headless",
         "opencv-python", "pyproj", "scipy", "matplotlib")  # fmt: skip


def list_images(folder: Path) -> list[Path]:
    """Image files of a folder, sorted by name (hidden files skipped)."""
    return sorted(
        p for p in folder.iterdir()
        if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".") and p.is_file()
    )  # fmt: skip


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (UnidentifiedImageError, OSError) as e:
        raise RecipeError(f"{path}: not a readable image ({e})") from None


@contextlib.contextmanager
def native_log(path: str | os.PathLike):
    """Send what native code (COLMAP's glog, Ceres, faiss) prints on fd 1/2 to ``path``
    (appended). Yields a text stream on the original stderr for progress lines, since Python's
    ``sys.stderr`` writes to the redirected fd meanwhile."""
    import pycolmap

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for s in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            s.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    old_glog = pycolmap.logging.alsologtostderr
    pycolmap.logging.alsologtostderr = True  # glog writes to fd 2, i.e. into the file
    f = open(path, "ab")  # noqa: SIM115 (closed in finally)
    progress = os.fdopen(os.dup(saved[2]), "w", buffering=1)
    try:
        os.dup2(f.fileno(), 1)
        os.dup2(f.fileno(), 2)
        yield progress
    finally:
        for s in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                s.flush()
        for fd, dup in saved.items():
            os.dup2(dup, fd)
            os.close(dup)
        f.close()
        progress.close()
        pycolmap.logging.alsologtostderr = old_glog


def colmap_reconstruction_stats(rec) -> dict:
    """Size and quality of a pycolmap Reconstruction (plain numbers for JSON)."""
    return {
        "registered_images": int(rec.num_reg_images()),
        "points3D": int(rec.num_points3D()),
        "observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else 0.0,
    }


def adjustment_options(*, loss_scale_px: float = 1.0, function_tolerance: float = 1e-6,
                       max_iterations: int | None = None, refine_intrinsics: bool = False):
    """pycolmap ``BundleAdjustmentOptions`` of our adjustments after the mapper (GCP-held,
    prior-held): Cauchy loss at ~1 px, so a few wrong tie points do not outweigh the control;
    Ceres' own function tolerance (COLMAP's 0 ran every adjustment to its iteration limit:
    34 s vs 8 s on a 48-frame scene, camera centres equal within 0.1 mm); one thread, so a
    rerun is bitwise the same; intrinsics fixed unless ``refine_intrinsics``."""
    import pycolmap

    opts = pycolmap.BundleAdjustmentOptions()
    if not refine_intrinsics:
        opts.refine_focal_length = opts.refine_principal_point = opts.refine_extra_params = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    opts.ceres.loss_function_scale = float(loss_scale_px)
    if max_iterations is not None:
        opts.ceres.solver_options.max_num_iterations = int(max_iterations)
    opts.ceres.solver_options.function_tolerance = float(function_tolerance)
    opts.ceres.solver_options.num_threads = 1
    opts.print_summary = False
    return opts
