"""Small helpers shared by the build stages."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

from ..errors import UavidError

__all__ = ["BuildError", "native_log", "tool_versions", "colmap_reconstruction_stats"]


class BuildError(UavidError):
    """A stage ran on valid inputs but could not do its work (e.g. COLMAP reconstructed
    nothing); the message says what failed and where its log is. CLI exit code 1."""

TOOLS = ("numpy", "pycolmap", "open3d-cpu", "open3d", "laspy", "lazrs", "opencv-python-headless",
         "opencv-python", "pyproj", "scipy", "matplotlib")  # fmt: skip


def tool_versions() -> dict[str, str]:
    """Versions of the libraries whose output lands in a stage's files (part of its record)."""
    from importlib import metadata

    out = {}
    for dist in TOOLS:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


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
