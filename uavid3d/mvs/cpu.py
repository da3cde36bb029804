"""The CPU back-end: plane-sweep depth maps (:mod:`.planesweep`) for every frame, the
multi-view geometric consistency filter, normals from depth, written as COLMAP depth/normal
maps (``.photometric.bin`` = raw sweep, ``.geometric.bin`` = consistency-filtered) for
pycolmap's ``stereo_fusion``. See :mod:`.planesweep` for why this is hand-written."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np

from .colmap_io import read_array, write_array
from .geometry import consistency_check, normals_from_depth
from .planesweep import SweepParams, View, sweep_view, to_gray

__all__ = ["run_cpu", "load_gray"]

log = logging.getLogger(__name__)


def load_gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        from ..errors import InputError

        raise InputError(f"{path}: not a readable image")
    return to_gray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


def run_cpu(model, mvs_root: Path, frames: list[str], sources: dict[str, list[str]],
            neighbours: dict[str, list[str]], ranges: dict[str, tuple[float, float]],
            conf: dict, masks: dict[str, np.ndarray] | None = None, *,
            checkpoint=None) -> dict:  # fmt: skip
    """Depth and normal maps for ``frames`` into ``mvs_root/stereo``. Returns per-frame stats
    (times, valid fractions) for the QA report. ``conf`` (a resolved one of
    :data:`.stage.CONFS`) keys: ``sweep`` (fields of
    :class:`SweepParams`), ``consistency`` (``max_reproj_px``, ``max_rel_depth``,
    ``min_consistent``, ``average``), ``normals`` (``step``, ``smooth``).

    Resumable: a frame whose raw sweep (``<name>.photometric.bin``, written atomically) exists
    is read back instead of swept again; the caller removes maps of other inputs first.
    ``checkpoint()`` is called after each swept frame."""
    params = SweepParams(**conf["sweep"])
    cc, nc = conf["consistency"], conf["normals"]
    grays: dict[str, np.ndarray] = {}

    def gray(n):
        if n not in grays:
            grays[n] = load_gray(model.image_path(n))
        return grays[n]

    raw_dir, stats = mvs_root / "stereo/depth_maps", {}
    for i, n in enumerate(frames):
        t0 = time.perf_counter()
        raw = raw_dir / f"{n}.photometric.bin"
        resumed = raw.is_file()
        if resumed:
            d = read_array(raw)
        else:
            ref = View(gray(n), model.cameras[n], model.poses[n])
            srcs = [View(gray(s), model.cameras[s], model.poses[s]) for s in sources[n]]
            if not srcs:
                d = np.zeros(model.cameras[n].shape, np.float32)
            else:
                d, _score = sweep_view(ref, srcs, ranges[n], params)
            if masks is not None and n in masks:
                d[~masks[n]] = 0
            write_array(raw, d)
        stats[n] = {"sweep_s": time.perf_counter() - t0, "photometric_valid": float((d > 0).mean()),
                    "depth_range": list(ranges[n]), "sources": list(sources[n])}  # fmt: skip
        if resumed:
            stats[n]["resumed"] = True
        elif checkpoint is not None:
            checkpoint()
        log.info("sweep %d/%d %s: %.2fs, %.1f%% valid", i + 1, len(frames), n,
                 stats[n]["sweep_s"], 100 * stats[n]["photometric_valid"])  # fmt: skip
        # Images only needed as sources of earlier frames can go (video: a sliding window).
        keep = set(frames[i + 1 : i + 6]) | {s for f in frames[i + 1 : i + 6] for s in sources[f]}
        for k in [k for k in grays if k not in keep]:
            del grays[k]
    _filter_all(model, raw_dir, mvs_root / "stereo/normal_maps", frames, neighbours, cc, nc, stats)
    return stats


def _filter_all(model, raw_dir: Path, normal_dir: Path, frames, neighbours, cc, nc, stats) -> None:
    """The consistency filter and normals of every frame (``<name>.geometric.bin``), from the
    raw sweeps on disk. Only the maps of the frame and its neighbours are held, read back as
    written (float32, so the same values as the sweep's): a bounded window, where keeping every
    frame's maps grew by two maps a frame (issue 17)."""
    window: dict[str, np.ndarray] = {}
    swept = set(frames)
    for i, n in enumerate(frames):
        t0 = time.perf_counter()
        nb = [m for m in neighbours[n] if m in swept]
        for m in [n, *nb]:
            if m not in window:
                window[m] = read_array(raw_dir / f"{m}.photometric.bin")
        count, mean = consistency_check(n, window, model.cameras, model.poses, nb,
                                        max_reproj_px=cc["max_reproj_px"],
                                        max_rel_depth=cc["max_rel_depth"])  # fmt: skip
        need = min(int(cc["min_consistent"]), len(nb))
        d = window[n]
        ok = (d > 0) & (count >= max(need, 1))
        if cc["average"]:
            # Mean of the own depth and the consistent neighbours' depths: less noise for fusion.
            d = np.where(count > 0, (d + mean * count) / (count + 1), d)
        d = np.where(ok, d, 0).astype(np.float32)
        nrm = normals_from_depth(d, model.cameras[n], step=nc["step"], smooth=nc["smooth"])
        d[np.abs(nrm).sum(axis=2) == 0] = 0  # COLMAP's fusion needs a normal per depth
        write_array(raw_dir / f"{n}.geometric.bin", d)
        write_array(normal_dir / f"{n}.geometric.bin", nrm)
        stats[n]["consistency_s"] = time.perf_counter() - t0
        stats[n]["geometric_valid"] = float((d > 0).mean())
        # Keep the maps the next frames need (video: their neighbours are nearby frames).
        ahead = frames[i + 1 : i + 6]
        keep = set(ahead) | {m for f in ahead for m in neighbours[f]}
        for k in [k for k in window if k not in keep]:
            del window[k]
