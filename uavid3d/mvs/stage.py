"""Dense stage: multi-view stereo (CUDA PatchMatch or the CPU plane sweep), fusion, cleaned
cloud, dense depth labels per frame and the LiDAR roof check (paper: dense labels C).

Entry point (hloc style)::

    from uavid3d.mvs.stage import main, CONFS
    record = main(CONFS["auto"], workspace, out, frames=[...], lidar=[...], lidar_shift=shift)

Inputs:
    conf: a preset from :data:`CONFS` (``"auto"``, ``"cpu-planesweep"``,
        ``"cpu-planesweep-fast"``, ``"cuda-patchmatch"``) or its name, or a dict with
        ``backend`` and any keys to override in that back-end's preset (merged deeply).
        ``backend: auto`` runs PatchMatch where ``pycolmap.has_cuda``, else the CPU sweep.
    workspace: an undistorted COLMAP workspace (``images/``, ``sparse/`` with cameras, posed
        images and sparse points, as ``pycolmap.undistort_images`` writes it), in the scene's
        metric world frame (after georeferencing). It is only read.
    out: output folder (created).
    frames: image names (as in the workspace) that get dense depth; default all. Every posed
        image of the workspace may serve as a source view of the CPU sweep.
    overwrite: recompute even when ``out/dense.json`` records the same inputs and conf.
    lidar, lidar_shift, lidar_classes: LAS/LAZ files for the roof check, the global shift to
        subtract from their coordinates (the world frame's shift), classes (default (6,)).
    lidar_crs: (scene CRS, the tiles' declared CRS or None for their headers): the roof check
        reprojects the LiDAR like the georeg stage does; None reads it as stored.
    masks: folder of horizon masks, ``<name>.png`` or ``<stem>.png`` per frame, 0 = no depth
        there (sky, horizon); used by the sweep, the fusion and the labels.

Outputs (under ``out``):
    ``mvs/``            the MVS workspace: images (link), sparse model with the principal
                        point shifted for COLMAP's MVS pixel convention (see
                        :mod:`.colmap_io`), ``stereo/{patch-match,fusion}.cfg``,
                        ``stereo/depth_maps|normal_maps/<name>.{photometric,geometric}.bin``
                        (COLMAP format; PatchMatch output on the CUDA back-end).
    ``fusion/``         the workspace fusion reads: the model with cameras and images
                        ``fusion_upsample`` times larger and the geometric maps resampled
                        onto that grid (see :func:`.dense.prepare_fusion_maps`).
    ``dense_cloud.ply`` the cleaned cloud that the labels are projected from (float32 points
                        and normals, world frame).
    ``fused.ply``       pycolmap ``stereo_fusion`` output, and ``fusion/`` keeps its maps,
                        only with ``conf["keep_intermediate"]`` (they are ~35 MB a frame).
    ``depth/<name without extension>.npy``  float32 z-depth (H, W) per frame, 0 = no label.
    ``qa.json``         back-end, timings, per-frame valid fractions and label coverage, LiDAR
                        roof distances (mean, median, 80th percentile).
    ``dense.json``      the stage record (:mod:`uavid3d.records`), written last: its key,
                        conf, back-end, frames, checksums of the outputs, versions. ``main``
                        returns its path.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import logging
import os
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from .. import records
from ..errors import InputError
from ..store import atomic_write_bytes, atomic_write_json
from ..versions import versions
from . import colmap_io, views
from .dense import FUSION_PRESETS, clean_cloud, fuse, prepare_fusion_maps, render_labels
from .planesweep import SweepParams

__all__ = ["CONFS", "main", "resolve_conf", "cuda_available", "depth_relpath"]

log = logging.getLogger(__name__)

_COMMON = {
    "views": {"num_sources": 4, "num_consistency": 4, "min_angle_deg": 1.0,
              "opt_angle_deg": 4.0, "max_angle_deg": 25.0},
    "depth_range": {"lo_pct": 1.0, "hi_pct": 99.0, "margin": [0.75, 1.3], "clip": None},
    "fusion_upsample": 2,
    "fusion": dict(FUSION_PRESETS["dense-labels"]),
    "clean": {"nb_neighbors": 20, "std_ratio": 2.0, "voxel": 0.1},
    "labels": {"window": [5, 7], "rel_threshold": 0.04, "size": None, "max_depth": None},
    "lidar": {"classes": [6], "k": 8},
    "num_threads": 2,
    # COLMAP's fusion with several threads merges points in a thread-dependent way (a few labels
    # differ between runs, measured); one thread keeps the published labels reproducible.
    "fusion_threads": 1,
    "keep_intermediate": False,
}

CONFS: dict[str, dict] = {
    "cpu-planesweep": {
        **copy.deepcopy(_COMMON),
        "backend": "cpu-planesweep",
        "sweep": dataclasses.asdict(SweepParams()),
        "consistency": {"max_reproj_px": 1.0, "max_rel_depth": 0.01, "min_consistent": 1,
                        "average": True},
        "normals": {"step": 2, "smooth": 5},
    },
    # COLMAP's dense pipeline with its geometric-consistency settings (the CLI defaults of
    # patch_match_stereo with geom_consistency=1 and filtering), then the same fusion and
    # label steps as the CPU back-end so that the two compare like for like.
    "cuda-patchmatch": {
        **copy.deepcopy(_COMMON),
        "backend": "cuda-patchmatch",
        # PatchMatch picks sources per pixel, so it gets more of them (COLMAP's undistorter
        # lists 20).
        "views": {**_COMMON["views"], "num_sources": 10},
        "patch_match": {"max_image_size": -1, "window_radius": 5, "window_step": 1,
                        "num_samples": 15, "num_iterations": 5, "ncc_sigma": 0.6,
                        "sigma_color": 0.2, "min_triangulation_angle": 1.0,
                        "incident_angle_sigma": 0.9, "geom_consistency": True,
                        "geom_consistency_regularizer": 0.3, "geom_consistency_max_cost": 3.0,
                        "filter": True, "filter_min_ncc": 0.1,
                        "filter_min_triangulation_angle": 3.0, "filter_min_num_consistent": 2,
                        "filter_geom_consistency_max_cost": 1.0, "gpu_index": "-1",
                        "depth_min": -1.0, "depth_max": -1.0},
    },
}
# Fusion at the image size: ~40 % less stage time, ~6 points less coverage (flat-urban seq1:
# 79.5 % vs 85.7 %, 125 s vs 193 s on the shared 2-core machine).
CONFS["cpu-planesweep-fast"] = {**copy.deepcopy(CONFS["cpu-planesweep"]), "fusion_upsample": 1}
CONFS["auto"] = {**copy.deepcopy(CONFS["cpu-planesweep"]), "backend": "auto"}

def cuda_available() -> bool:
    """Whether this pycolmap build has CUDA (PatchMatch needs it)."""
    import pycolmap

    return bool(getattr(pycolmap, "has_cuda", False))


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def resolve_conf(conf: dict | str) -> dict:
    """The full conf that runs: the preset of ``conf['backend']`` (``auto`` picks
    ``cuda-patchmatch`` where pycolmap has CUDA, else ``cpu-planesweep``) with ``conf`` merged
    over it; ``backend`` is the back-end that will run."""
    if isinstance(conf, str):
        if conf not in CONFS:
            raise InputError(f"unknown dense conf {conf!r}; choose one of {sorted(CONFS)}")
        conf = CONFS[conf]
    backend = conf.get("backend", "auto")
    if backend == "auto":
        backend = "cuda-patchmatch" if cuda_available() else "cpu-planesweep"
        # An auto conf carries the CPU preset's values; only its non-default keys override.
        over = {k: v for k, v in conf.items() if CONFS["auto"].get(k) != v and k != "backend"}
    else:
        over = {k: v for k, v in conf.items() if k != "backend"}
    if backend not in ("cpu-planesweep", "cuda-patchmatch"):
        raise InputError(f"dense conf: backend must be auto, cpu-planesweep or cuda-patchmatch, "
                         f"got {backend!r}")  # fmt: skip
    if backend == "cuda-patchmatch" and not cuda_available():
        raise InputError("dense conf: backend cuda-patchmatch needs pycolmap with CUDA "
                         "(pip install pycolmap-cuda12, the 'cuda' extra, on a CUDA machine); "
                         "use cpu-planesweep or auto here")  # fmt: skip
    out = _merge(CONFS[backend], over)
    out["backend"] = backend
    return out


def depth_relpath(name: str) -> str:
    """``depth/<image name without extension>.npy`` (sub-folders of the name kept)."""
    p = Path(name)
    return (Path("depth") / p.with_suffix(".npy")).as_posix()


# Libraries whose output lands in the stage's files (their versions are in its key).
DISTS = ("pycolmap", "pycolmap-cuda12", "open3d-cpu", "open3d", "opencv-python-headless", "opencv-python", "numpy")


def _load_masks(mask_dir: Path | None, names, cameras) -> dict[str, np.ndarray] | None:
    if mask_dir is None:
        return None
    mask_dir = Path(mask_dir)
    if not mask_dir.is_dir():
        raise InputError(f"{mask_dir}: mask folder missing")
    out = {}
    for n in names:
        cands = [mask_dir / f"{n}.png", mask_dir / n, mask_dir / f"{Path(n).stem}.png"]
        p = next((c for c in cands if c.is_file()), None)
        if p is None:
            continue
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise InputError(f"{p}: unreadable mask image")
        cam = cameras[n]
        if m.shape != cam.shape:
            m = cv2.resize(m, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
        out[n] = m > 0
    return out


def _versions() -> dict:
    return {**versions(DISTS, runtime=False), "pycolmap_cuda": cuda_available()}


def _key(workspace: Path, model, frames, conf, extra, masks) -> str:
    """The stage's key (see :mod:`uavid3d.records`): the sparse model and the masks (content),
    the images (name, size, mtime), frames, conf, code and library versions."""
    return records.digest({
        "sparse": records.output_files(workspace / "sparse"),
        "images": records.fingerprint([model.image_path(n) for n in model.names], workspace),
        "masks": records.output_files(Path(masks)) if masks is not None else None,
        "frames": frames, "conf": conf, "extra": extra,
        "code": records.code_hash(records.imported_modules(__name__)), "versions": _versions(),
    })  # fmt: skip


def _valid_record(rec_path: Path, key: str) -> dict | None:
    """The record at ``rec_path`` when it holds ``key`` and every output has its checksum."""
    _, rec = records.read_record(rec_path, key)
    if rec is None or records.changed_outputs(rec["outputs"], records.file_digests(rec_path.parent, rec["outputs"])):
        return None
    return rec


def _posed_frames(model, frames, workspace: Path) -> list[str]:
    if frames is None:
        return list(model.names)
    missing = [f for f in frames if f not in model.cameras]
    if missing:
        raise InputError(f"{workspace / 'sparse'}: frames not posed in the model: {missing[:5]}"
                         + (" ..." if len(missing) > 5 else ""))  # fmt: skip
    return frames


@dataclasses.dataclass
class _Plan:
    """Per frame: source views of the sweep, neighbours of the consistency check, depth range."""

    sources: dict
    neighbours: dict
    ranges: dict


def _plan_views(model, frames, conf) -> _Plan:
    vc = conf["views"]
    pool = list(model.names) if conf["backend"] == "cpu-planesweep" else list(frames)
    sel = dict(min_angle_deg=vc["min_angle_deg"], opt_angle_deg=vc["opt_angle_deg"],
               max_angle_deg=vc["max_angle_deg"])  # fmt: skip
    sources = {f: views.select_sources(model, f, pool, vc["num_sources"], **sel) for f in frames}
    neighbours = {f: views.select_sources(model, f, frames, vc["num_consistency"], **sel)
                  for f in frames}  # fmt: skip
    dr = conf["depth_range"]
    ranges = {f: views.depth_range(model, f, lo_pct=dr["lo_pct"], hi_pct=dr["hi_pct"],
                                   margin=tuple(dr["margin"]), clip=dr["clip"]) for f in frames}  # fmt: skip
    return _Plan(sources, neighbours, ranges)


def _mvs_workspace(out: Path, workspace: Path, model, frames, sources, key: str, overwrite: bool) -> Path:
    """``out/mvs``: the model, the configs; depth maps of other inputs removed, those of the
    same inputs (tagged with the key) kept for the sweep to resume from."""
    mvs = out / "mvs"
    tag = mvs / "stereo" / ".inputs"
    if (mvs / "stereo").exists() and not (tag.is_file() and tag.read_text() == key and not overwrite):
        for sub in ("depth_maps", "normal_maps", "consistency_graphs"):
            shutil.rmtree(mvs / "stereo" / sub, ignore_errors=True)
    _drop_cut_maps(mvs / "stereo")
    colmap_io.write_workspace(mvs, model.names, model.cameras, model.poses,
                              image_dir=workspace / "images", points=model.points,
                              observations=model.observations if model.observations else None,
                              shift_principal_point=True)  # fmt: skip
    colmap_io.write_configs(mvs, frames, sources)
    tag.write_text(key)
    return mvs


def _drop_cut_maps(stereo: Path) -> None:
    """Remove the depth and normal maps a kill cut short. COLMAP's PatchMatch writes them in
    place and skips a frame whose two maps exist, so a resumed run would read a truncated one
    (the CPU sweep writes atomically: nothing to do there)."""
    for p in sorted(stereo.glob("*_maps/*.bin")):
        with open(p, "rb") as f:
            head = f.read(64)
        dims = head.split(b"&")[:3]
        try:
            w, h, c = (int(d) for d in dims)
            want = len(b"&".join(dims)) + 1 + 4 * w * h * c
        except ValueError:
            want = -1
        if p.stat().st_size != want:
            log.warning("%s: cut short by an interrupted run (%d bytes, %d expected): removed", p,
                        p.stat().st_size, want)  # fmt: skip
            p.unlink()


def _write_masks(mvs: Path, mask_arrays) -> Path | None:
    """The masks as fusion reads them (``mvs/masks/<name>.png``); None without masks."""
    if not mask_arrays:
        return None
    mask_dir = mvs / "masks"
    for n, m in mask_arrays.items():
        ok, buf = cv2.imencode(".png", m.astype(np.uint8) * 255)
        atomic_write_bytes(mask_dir / f"{n}.png", buf.tobytes())
    return mask_dir


def _depth_maps(model, mvs: Path, frames, plan: _Plan, conf, mask_arrays, checkpoint) -> dict:
    if conf["backend"] == "cpu-planesweep":
        from .cpu import run_cpu

        return run_cpu(model, mvs, frames, plan.sources, plan.neighbours, plan.ranges, conf, mask_arrays,
                       checkpoint=checkpoint)  # fmt: skip
    from .cuda import run_cuda

    return run_cuda(mvs, frames, conf["patch_match"], num_threads=conf["num_threads"])


def _fuse(out: Path, mvs: Path, frames, conf, mask_dir) -> tuple[np.ndarray, np.ndarray]:
    """Fused points and normals, sorted (see below)."""
    fws = prepare_fusion_maps(mvs, out / "fusion", frames, int(conf["fusion_upsample"]))
    pts, nrm = fuse(fws, out / "fused.ply", options=conf["fusion"], mask_dir=mask_dir,
                    num_threads=conf["fusion_threads"])  # fmt: skip
    if not conf["keep_intermediate"]:
        # The upsampled maps (~35 MB a frame) and the raw cloud are derived data.
        (out / "fused.ply").unlink(missing_ok=True)
        if fws != mvs:
            shutil.rmtree(fws / "stereo", ignore_errors=True)
            shutil.rmtree(fws / "images", ignore_errors=True)
    # COLMAP's multi-threaded fusion emits points in a thread-dependent order; sorted, the
    # cleaned cloud (voxel means) and thus the labels do not depend on it.
    order = np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0]))
    pts = pts[order]
    if len(nrm) == len(order):
        nrm = nrm[order]
    return pts, nrm


def _label_stats(d: np.ndarray) -> dict:
    v = d[d > 0]
    return {"labelled": float((d > 0).mean()),
            "depth_min": float(v.min()) if len(v) else None,
            "depth_median": float(np.median(v)) if len(v) else None,
            "depth_max": float(v.max()) if len(v) else None}  # fmt: skip


def _write_labels(out: Path, cloud: np.ndarray, model, frames, conf, mask_arrays) -> tuple[dict, list]:
    """``depth/<name>.npy`` per frame; returns the per-frame label figures and the labelled
    views (camera at the label size, pose, label file) for the roof check, which reads the
    labels back one at a time (holding them all grew by a label map a frame)."""
    lc = conf["labels"]
    stats, views_for_qa = {}, []
    # float32 is exact enough near the origin of the shifted world frame and halves the
    # projector's memory traffic.
    for n, d in render_labels(cloud.astype(np.float32), model.cameras, model.poses, frames,
                              label_size=lc["size"], masks=mask_arrays,
                              window=tuple(lc["window"]) if lc["window"] else None,
                              rel_threshold=lc["rel_threshold"], max_depth=lc["max_depth"]):  # fmt: skip
        buf = io.BytesIO()
        np.save(buf, d.astype(np.float32))
        atomic_write_bytes(out / depth_relpath(n), buf.getvalue())
        cam = model.cameras[n]
        if d.shape != cam.shape:
            cam = cam.resize(d.shape[1], d.shape[0])
        views_for_qa.append((cam, model.poses[n], out / depth_relpath(n)))
        stats[n] = _label_stats(d)
    return stats, views_for_qa


def _roof_check(cloud: np.ndarray, lidar: list[Path], lidar_shift, views_for_qa, conf, lidar_crs=None) -> dict | None:
    """Distances of the cleaned cloud to the LiDAR's roof points (None without LiDAR)."""
    if not lidar:
        return None
    from .qa import lidar_check, read_lidar_points

    lo, hi = cloud.min(axis=0) - 5.0, cloud.max(axis=0) + 5.0
    to_crs, las_crs = lidar_crs or (None, None)
    L = read_lidar_points(lidar, classes=tuple(conf["lidar"]["classes"]), shift=lidar_shift,
                          bbox=(lo, hi), to_crs=to_crs, las_crs=las_crs)  # fmt: skip
    views = ((cam, T, np.load(path)) for cam, T, path in views_for_qa)
    roof = lidar_check(cloud, L, views=views, k=conf["lidar"]["k"])
    roof["classes"] = list(conf["lidar"]["classes"])
    log.info("LiDAR roof check: %s", roof["point_to_surface"])
    return roof


class _Timer:
    """Wall and CPU seconds (all threads: comparable on a shared machine) of the steps."""

    def __init__(self):
        self.t0, self.c0 = time.perf_counter(), time.process_time()
        self.times: dict[str, float] = {}
        self._t, self._c = self.t0, self.c0

    def lap(self, name: str) -> None:
        t, c = time.perf_counter(), time.process_time()
        self.times[name], self.times[f"{name}_cpu"] = t - self._t, c - self._c
        self._t, self._c = t, c

    def total(self) -> tuple[float, float]:
        return time.perf_counter() - self.t0, time.process_time() - self.c0


def main(conf: dict | str, workspace: Path, out: Path, *, frames: list[str] | None = None,
         overwrite: bool = False, lidar: list[Path] | None = None,
         lidar_shift=(0.0, 0.0, 0.0), lidar_crs=None, masks: Path | None = None,
         checkpoint=None) -> Path:  # fmt: skip
    """Run the dense stage; see the module docstring for inputs and outputs. Returns the path
    of the stage record ``out/dense.json``.

    An interrupted run resumes: depth maps already in ``out/mvs/stereo`` for the same inputs
    (tagged there with the stage's key) are reused; maps of other inputs are removed.
    ``checkpoint()`` is called after each frame's depth map (the builder's kill hook)."""
    workspace, out = Path(workspace), Path(out)
    conf = resolve_conf(conf)
    model = colmap_io.read_workspace(workspace)
    frames = _posed_frames(model, frames, workspace)
    lidar = [Path(p) for p in (lidar or [])]
    extra = {"lidar": [str(p) for p in lidar], "lidar_shift": [float(v) for v in lidar_shift],
             "masks": str(masks) if masks else None}  # fmt: skip
    key = _key(workspace, model, frames, conf, extra, masks)
    rec_path = out / "dense.json"
    if not overwrite and (rec := _valid_record(rec_path, key)) is not None:
        log.info("dense stage: %s is up to date (back-end %s)", rec_path, rec["backend"])
        return rec_path
    rec_path.unlink(missing_ok=True)  # outputs are being rewritten: never leave a stale record beside them
    out.mkdir(parents=True, exist_ok=True)
    timer = _Timer()
    log.info("dense stage: back-end %s on %d frames of %s", conf["backend"], len(frames), workspace)
    cv2.setNumThreads(int(conf["num_threads"]) if conf["num_threads"] > 0 else -1)
    plan = _plan_views(model, frames, conf)
    mvs = _mvs_workspace(out, workspace, model, frames, plan.sources, key, overwrite)
    mask_arrays = _load_masks(masks, frames, model.cameras)
    mask_dir = _write_masks(mvs, mask_arrays)
    timer.lap("setup")
    per_frame = _depth_maps(model, mvs, frames, plan, conf, mask_arrays, checkpoint)
    timer.lap("mvs")
    pts, nrm = _fuse(out, mvs, frames, conf, mask_dir)
    timer.lap("fusion")
    keep = clean_cloud(pts, **conf["clean"])
    cloud = pts[keep]
    _write_ply(out / "dense_cloud.ply", cloud, nrm[keep] if len(nrm) == len(pts) else None)
    timer.lap("clean")
    label_stats, views_for_qa = _write_labels(out, cloud, model, frames, conf, mask_arrays)
    timer.lap("labels")
    roof = _roof_check(cloud, lidar, lidar_shift, views_for_qa, conf, lidar_crs)
    qa = _qa(conf["backend"], frames, pts, cloud, timer, label_stats, per_frame, roof)
    atomic_write_json(out / "qa.json", qa)
    names = [*(depth_relpath(n) for n in label_stats), "qa.json", "dense_cloud.ply"]
    names += ["fused.ply"] if (out / "fused.ply").exists() else []
    records.write_record(rec_path, key, records.file_digests(out, names), stage="dense", backend=conf["backend"],
                         conf=conf, workspace=str(workspace), frames=frames, inputs=extra,
                         versions=_versions(), times_s=qa["times_s"])  # fmt: skip
    log.info("dense stage done with back-end %s in %.1fs: %s", conf["backend"], qa["times_s"]["total"], rec_path)
    return rec_path


def _qa(backend: str, frames, pts, cloud, timer: _Timer, label_stats, per_frame, roof) -> dict:
    """``qa.json``: back-end, sizes, timings, per-frame figures, the roof check."""
    t = timer.times
    total, total_cpu = timer.total()
    return {
        "backend": backend,
        "cuda_available": cuda_available(),
        "n_frames": len(frames),
        "n_fused_points": int(len(pts)),
        "n_cloud_points": int(len(cloud)),
        "times_s": {"mvs": t["mvs"], "mvs_per_frame": t["mvs"] / max(len(frames), 1), "fusion": t["fusion"],
                    "clean": t["clean"], "labels": t["labels"], "total": total,
                    "mvs_cpu": t["mvs_cpu"], "total_cpu": total_cpu},  # fmt: skip
        "mean_labelled": float(np.mean([s["labelled"] for s in label_stats.values()])),
        "lidar_roof_check": roof,
        "frames": {n: {**per_frame.get(n, {}), **label_stats.get(n, {})} for n in frames},
    }


def _write_ply(path: Path, points: np.ndarray, normals: np.ndarray | None) -> None:
    """Binary PLY with float32 positions and normals (half the size of open3d's legacy
    float64 writer; the world frame is shifted near the origin, so float32 is exact enough)."""
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(points.astype(np.float32)))
    if normals is not None:
        pc.point.normals = o3d.core.Tensor(normals.astype(np.float32))
    tmp = path.with_name(f".{path.name}.tmp.ply")
    o3d.t.io.write_point_cloud(str(tmp), pc, write_ascii=False)
    os.replace(tmp, path)
