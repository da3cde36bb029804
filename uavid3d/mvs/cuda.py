"""The CUDA back-end: COLMAP's PatchMatch stereo (``pycolmap.patch_match_stereo``, from the
``cuda`` extra ``pycolmap-cuda12``) with its geometric-consistency settings; it writes
``stereo/depth_maps|normal_maps/<name>.{photometric,geometric}.bin`` itself."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from .colmap_io import read_array

__all__ = ["run_cuda"]

log = logging.getLogger(__name__)


def run_cuda(mvs_root: Path, frames: list[str], options: dict, *, num_threads: int = -1) -> dict:
    """PatchMatch on the MVS workspace (``patch-match.cfg`` lists ``frames`` and sources that
    are frames too, since the geometric pass needs every source's photometric map)."""
    import pycolmap

    if not getattr(pycolmap, "has_cuda", False):
        raise RuntimeError("pycolmap has no CUDA: patch_match_stereo cannot run here")
    opts = pycolmap.PatchMatchOptions()
    for k, v in options.items():
        setattr(opts, k, v)
    opts.num_threads = int(num_threads)
    t0 = time.perf_counter()
    pycolmap.patch_match_stereo(str(mvs_root), workspace_format="COLMAP", options=opts)
    dt = time.perf_counter() - t0
    itype = "geometric" if options["geom_consistency"] else "photometric"
    stats = {}
    for n in frames:
        p = mvs_root / "stereo/depth_maps" / f"{n}.{itype}.bin"
        d = read_array(p) if p.exists() else None
        stats[n] = {"patch_match_s": dt / max(len(frames), 1),
                    "geometric_valid": float((d > 0).mean()) if d is not None else 0.0}  # fmt: skip
    log.info("PatchMatch (CUDA) on %d frames: %.1fs", len(frames), dt)
    return stats
