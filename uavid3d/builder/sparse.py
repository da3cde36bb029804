"""Stage ``sparse``: the paper's sparse labels C*: georeferenced SfM points, filtered by track
length and reprojection error (and the outlier removal of ``georeg``), projected into every
registered frame with the shared occlusion-aware projector :func:`uavid3d.project.project_points`.

Outputs: ``depth/<frame_id>.npy`` (float32 z-depth, metres, 0 = none; masked pixels of the
recipe's masks are 0), ``points.npy`` (the points used, world frame), ``sparse.json`` (per
frame: points in view, labelled pixels, coverage, min/median/max depth).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from ..store import atomic_write_bytes, atomic_write_json

__all__ = ["confs", "main", "select_points", "project_frame_task"]

confs = {"default": {"min_track_length": 3, "max_reproj_error": 1.5, "window": [5, 7], "rel_threshold": 0.04}}


def _save_npy(path: Path, arr: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def select_points(rec, *, min_track_length: int, max_reproj_error: float, inliers: np.ndarray | None = None):
    """(ids, xyz) of the points of a pycolmap Reconstruction that pass the filters, in id
    order."""
    ids = np.array(sorted(rec.points3D), dtype=np.int64)
    if inliers is not None:
        ids = ids[np.isin(ids, inliers)]
    if len(ids) == 0:
        return ids, np.zeros((0, 3))
    p3 = rec.points3D
    tl = np.array([p3[i].track.length() for i in ids])
    err = np.array([p3[i].error for i in ids])
    ok = (tl >= min_track_length) & (err <= max_reproj_error)
    ids = ids[ok]
    return ids, np.array([p3[i].xyz for i in ids]).reshape(-1, 3)


def depth_stats(depth: np.ndarray) -> dict:
    """Coverage and depth figures of one map (the paper's Fig. 3b: the max after dropping the
    top 1 % of values, which are small horizon patches)."""
    v = depth[depth > 0]
    if v.size == 0:
        return {"pixels": 0, "coverage": 0.0, "min_m": None, "median_m": None, "max_m": None, "max99_m": None}
    return {"pixels": int(v.size), "coverage": float(v.size / depth.size), "min_m": float(v.min()),
            "median_m": float(np.median(v)), "max_m": float(v.max()), "max99_m": float(np.percentile(v, 99))}  # fmt: skip


def project_frame_task(points_path: str, K: list, hw: list, cam_from_world: list, dst: str,
                       window, rel_threshold: float, mask_path: str | None) -> dict:  # fmt: skip
    """One frame's sparse depth. Deterministic and idempotent (the output is rewritten with the
    same bytes)."""
    from ..camera import Camera
    from ..project import project_points

    pts = np.load(points_path, mmap_mode="r", allow_pickle=False)
    cam = Camera(np.asarray(K), int(hw[1]), int(hw[0]))
    res = project_points(np.asarray(pts), cam, np.asarray(cam_from_world), window=tuple(window),
                         rel_threshold=rel_threshold, return_index=True)  # fmt: skip
    depth = res.depth
    if mask_path is not None:
        import cv2

        m = cv2.imread(mask_path, cv2.IMREAD_GRAYSCALE)
        depth = np.where(m > 0, depth, 0).astype(np.float32)
    _save_npy(Path(dst), depth.astype(np.float32))
    return {"in_view": res.n_in_view, "occluded": res.n_occluded, **depth_stats(depth)}


def main(conf: dict, frames_dir: Path, georeg_dir: Path, out: Path, overwrite: bool = False, *,
         executor=None, checkpoint=None) -> Path:  # fmt: skip
    """Sparse depth for every registered frame; returns ``out/sparse.json``."""
    import pycolmap

    from ..camera import from_pycolmap, pose_from_pycolmap
    from .executor import LocalExecutor
    from .frames import read_frames_json

    conf = {**confs["default"], **(conf or {})}
    out = Path(out)
    if (out / "sparse.json").exists() and not overwrite:
        return out / "sparse.json"
    executor = executor or LocalExecutor()
    rec = pycolmap.Reconstruction(str(Path(georeg_dir) / "model"))
    inl = Path(georeg_dir) / "inliers.npy"
    inliers = np.load(inl, allow_pickle=False) if inl.exists() else None
    ids, xyz = select_points(rec, min_track_length=int(conf["min_track_length"]),
                             max_reproj_error=float(conf["max_reproj_error"]), inliers=inliers)  # fmt: skip
    _save_npy(out / "points.npy", xyz.astype(np.float64))
    frames = read_frames_json(frames_dir)["frames"]
    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    tasks, fids = [], []
    for f in frames:
        im = by_name.get(str(Path(f["image"]).relative_to("images")))
        if im is None:
            continue
        cam = from_pycolmap(rec.cameras[im.camera_id])
        mask = str(Path(frames_dir) / f["mask"]) if f.get("mask") else None
        tasks.append((str(out / "points.npy"), cam.K.tolist(), [cam.height, cam.width],
                      pose_from_pycolmap(im.cam_from_world()).tolist(), str(out / "depth" / f"{f['frame_id']}.npy"),
                      list(conf["window"]), float(conf["rel_threshold"]), mask))  # fmt: skip
        fids.append(f["frame_id"])
    (out / "depth").mkdir(parents=True, exist_ok=True)
    done = (lambda i, r: checkpoint()) if checkpoint else None
    stats = executor.run_all(project_frame_task, tasks, desc="sparse depth", on_done=done)
    summary = {"conf": conf, "points": int(len(ids)), "frames": dict(zip(fids, stats, strict=True))}
    atomic_write_json(out / "sparse.json", summary)
    return out / "sparse.json"


def read_sparse_json(sparse_dir: Path) -> dict:
    return json.loads((Path(sparse_dir) / "sparse.json").read_text())
