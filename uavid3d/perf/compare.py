"""Compare a built scene with exact ground truth in the same canonical layout (the synthetic
world's ``gt/``): registration, camera centres, scale, rotation, and the depth labels at the
labelled pixels. Used by the tests and to report the builder's accuracy; the build itself never
reads ground truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..camera import camera_center
from ..store import read_scene

__all__ = ["compare_to_gt"]


def compare_to_gt(built_dir: str | Path, gt_dir: str | Path, *, depth: bool = True) -> dict:
    """Figures of a built scene against its GT scene (both canonical scene folders).

    * ``registered_fraction``: built frames / GT frames;
    * ``centre_error_m``: camera centres in the GT world frame (global shifts accounted for):
      max, mean, median;
    * ``scale``: the scale of the best similarity built -> GT over the camera centres (1 = exact;
      ``scale_error`` = |scale - 1|), and the median ratio of pairwise centre distances;
    * ``rotation_error_deg``: max and median angle between built and GT camera rotations;
    * ``depth``: at the pixels the built depth labels, |D - D*| / D* against GT: the median over
      all labelled pixels, the median and mean over frames of the per-frame mean AbsRel, and
      the fraction of pixels within 1 %;
    * ``dense``: for the frames published with dense labels, the dense-label figures of
      :func:`uavid3d.mvs.qa.depth_vs_gt` inside the scene's depth range (coverage = labelled /
      GT pixels in range; AbsRel and the other metrics on the labelled ones), mean and worst
      frame.
    """
    b, g = read_scene(built_dir), read_scene(gt_dir)
    shift = np.asarray(b.meta.global_shift) - np.asarray(g.meta.global_shift)
    gt_by = {f.frame_id: f for f in g.frames}
    common = [f for f in b.frames if f.frame_id in gt_by]
    out: dict = {"scene": b.scene_id, "gt_frames": len(g.frames), "built_frames": len(b.frames),
                 "registered_fraction": len(common) / max(1, len(g.frames))}  # fmt: skip
    if not common:
        return out
    Cb = np.array([camera_center(f.cam_from_world) + shift for f in common])
    Cg = np.array([camera_center(gt_by[f.frame_id].cam_from_world) for f in common])
    e = np.linalg.norm(Cb - Cg, axis=1)
    out["centre_error_m"] = {"max": float(e.max()), "mean": float(e.mean()), "median": float(np.median(e))}
    # Umeyama scale of built -> GT centres (translation and rotation free).
    mb, mg = Cb.mean(0), Cg.mean(0)
    xb, xg = Cb - mb, Cg - mg
    U, S, Vt = np.linalg.svd(xg.T @ xb / len(Cb))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    s = float(np.trace(np.diag(S) @ D) / (np.sum(xb**2) / len(Cb)))
    db = np.linalg.norm(Cb[:, None] - Cb[None], axis=-1)
    dg = np.linalg.norm(Cg[:, None] - Cg[None], axis=-1)
    far = dg > 0.25 * dg.max()
    ratio = float(np.median(db[far] / dg[far])) if far.any() else float("nan")
    out["scale"] = {"umeyama": s, "pairwise_median": ratio, "scale_error": abs(s - 1.0),
                    "pairwise_error": abs(ratio - 1.0)}  # fmt: skip
    ang = []
    for f in common:
        R = f.cam_from_world[:3, :3] @ gt_by[f.frame_id].cam_from_world[:3, :3].T
        ang.append(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    out["rotation_error_deg"] = {"max": float(np.max(ang)), "median": float(np.median(ang))}
    if depth:
        import cv2

        from ..mvs.qa import depth_vs_gt, summarize_depth_vs_gt

        rel_all, per_frame, dense_rows = [], [], []
        for f in common:
            d = b.load_depth(f.frame_id)
            gd = g.load_depth(f.frame_id)
            if gd.shape != d.shape:  # GT at another size: nearest, so no mixing across edges
                gd = cv2.resize(gd, (d.shape[1], d.shape[0]), interpolation=cv2.INTER_NEAREST)
            if f.kind == "dense":  # before the skip below: an empty dense map counts as 0 coverage
                dense_rows.append(depth_vs_gt(d, gd, b.meta.depth_range))
            m = (d > 0) & (gd > 0)
            if not m.any():
                continue
            r = np.abs(d[m] - gd[m]) / gd[m]
            rel_all.append(r)
            per_frame.append(float(r.mean()))
        if rel_all:
            r = np.concatenate(rel_all)
            out["depth"] = {"pixels": int(r.size), "pixel_median_abs_rel": float(np.median(r)),
                            "frame_median_abs_rel": float(np.median(per_frame)),
                            "frame_mean_abs_rel": float(np.mean(per_frame)),
                            "within_1pct": float(np.mean(r < 0.01)), "frames": len(per_frame)}  # fmt: skip
        dense = summarize_depth_vs_gt(dense_rows)
        if dense is not None:
            out["dense"] = dense
    return out
