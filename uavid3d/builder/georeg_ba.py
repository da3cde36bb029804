"""The georeg stage's final bundle adjustment in the world frame, held by the GCPs.

After the similarity to the LiDAR, the model can still be bent (a forward pass of a dozen
frames bends by decimetres: GCP residuals of 0.1-0.2 m in a pattern, camera centres 0.3 m off
the truth while a similarity fits the LiDAR). Here every GCP seen in two or more registered
frames becomes a *constant* 3D point at its surveyed position with its image observations, and
pycolmap's bundle adjuster refines all poses and points against the tie points and those
control points together (Cauchy loss, so that wrong tie points do not win over the GCPs);
intrinsics stay fixed (calibrated, or fixed by the undistortion).
The adjustment runs on a copy with the control points added; the poses and points go back
to the model, which keeps no trace of them.
"""

from __future__ import annotations

import numpy as np

from .common import adjustment_options

__all__ = ["gcp_bundle_adjustment"]


def gcp_bundle_adjustment(rec, gcps: dict, *, min_gcps: int = 3, loss_scale_px: float = 1.0,
                          max_iterations: int = 300, function_tolerance: float = 1e-6) -> dict:
    """Adjust ``rec`` (world frame) in place with ``gcps`` ``{name: [(uv, image_id, xyz)]}`` as
    control points; returns a report (skipped with the reason where fewer than ``min_gcps``
    GCPs have two views)."""
    import pycolmap

    used = {n: v for n, v in sorted(gcps.items()) if len({iid for _, iid, _ in v}) >= 2}
    if len(used) < min_gcps:
        return {"ran": False, "why": f"{len(used)} GCPs seen in two or more frames ({min_gcps} needed)"}
    work = pycolmap.Reconstruction(rec)
    cfg = pycolmap.BundleAdjustmentConfig()
    for iid in sorted(work.reg_image_ids()):
        cfg.add_image(iid)
    for cid in sorted(work.cameras):
        cfg.set_constant_cam_intrinsics(cid)
    n_obs = 0
    for _, views in used.items():
        track = pycolmap.Track()
        for uv, iid, _ in views:
            im = work.images[iid]
            im.points2D.append(pycolmap.Point2D(np.asarray(uv, dtype=np.float64)))
            track.add_element(iid, im.num_points2D() - 1)
            n_obs += 1
        cfg.add_constant_point(work.add_point3D(np.asarray(views[0][2], dtype=np.float64), track))
    # Cauchy at ~1 px: a few wrong tie points (cars that moved, repeated texture) otherwise
    # outweigh the GCPs; with the squared loss the adjustment took a scene whose cameras were
    # 0.09 m from the truth to 0.15 m, with Cauchy to 0.075 m.
    opts = adjustment_options(loss_scale_px=loss_scale_px, function_tolerance=function_tolerance,
                              max_iterations=max_iterations)  # fmt: skip
    before = _centres(work)
    summary = pycolmap.create_default_bundle_adjuster(opts, cfg, work).solve()
    for iid in rec.reg_image_ids():
        im, w = rec.images[iid], work.images[iid]
        rec.frames[im.frame_id].set_cam_from_world(im.camera_id, w.cam_from_world())
    for pid in rec.point3D_ids():
        rec.points3D[pid].xyz = work.points3D[pid].xyz
    rec.update_point_3d_errors()
    moved = np.linalg.norm(_centres(rec) - before, axis=1)
    return {"ran": True, "gcps": len(used), "gcp_observations": n_obs,
            "termination": str(getattr(summary, "termination_type", "")).split(".")[-1],
            "camera_shift_median_m": float(np.median(moved)), "camera_shift_max_m": float(np.max(moved))}  # fmt: skip


def _centres(rec) -> np.ndarray:
    return np.array([rec.images[i].projection_center() for i in sorted(rec.reg_image_ids())])
