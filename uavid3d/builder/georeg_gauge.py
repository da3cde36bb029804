"""``georef.gauge: joint`` (opt-in): where the whole (GCP-adjusted) model sits in the world,
from the LiDAR and the GCPs together, each by what it measures.

After the GCP bundle adjustment the model's shape is what the tie points and the GCPs give,
but its *gauge* (the similarity by which it could still move as one body) is held by the GCP
observations alone. On the demo's four scenes the SfM shape is within 1-2 cm of the truth
(camera centres after the best similarity onto the true poses) while the published cameras
were 0.05-0.14 m off: that error is the gauge, as ``camera_sigma`` predicts (georeg_qa).

Here the gauge is re-solved as one weighted least-squares problem in the similarity's 7
parameters: the GCP reprojection residuals at their own pixel noise (their RMS at the GCP-only
fit), which weighs each GCP by what its views pin, direction by direction, plus the robust
point-to-plane distances of the SfM points to the stable-class LiDAR (as the refinement before
the adjustment, :func:`uavid3d.builder.icp.robust_refine`: one residual per voxel, Tukey). The
result is kept only where it is consistent with the GCPs: their chi-square may rise by at most
the ``gauge_chi2_p`` quantile of chi2(7) over the GCP-only fit; otherwise the adjustment's
gauge stays and the report says why.

Why it is not the default (docs/conventions.md, "Geometry QA", measured): it helped where the
SfM points lie on the LiDAR (flat-urban: 7 of 10 builds closer, a median 0.155 -> 0.085 m at
best) and hurt where the LiDAR pulls the model along a direction the GCPs hardly see
(hilly-mixed: 7 of 10 builds further, the cameras lifted by 0.06-0.21 m in the 4 measured);
the chi-square test catches only the larger disagreements (flat-shallow's SfM points, 0.2 m
too close to the cameras).
"""

from __future__ import annotations

import numpy as np

from .georeg_qa import QaInputs, gcp_jacobian, gcp_views
from .icp import _rotvec, _thin, apply_sim3, point_to_plane_system, pycolmap_sim3

__all__ = ["joint_gauge"]


def _sim3_step(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The similarity of parameters x (rotation vector, translation, log scale) about c."""
    U = np.eye(4)
    U[:3, :3] = np.exp(x[6]) * _rotvec(x[:3])
    U[:3, 3] = c + x[3:6] - U[:3, :3] @ c
    return U


def _fit(rec, views, c, conf, sigma_px: float = 1.0, lidar=None) -> np.ndarray:
    """Gauss-Newton for the similarity: the GCP reprojections (at ``sigma_px``) and, with
    ``lidar`` = (SfM points, QaInputs), their point-to-plane distances, coarse to fine in the
    LiDAR search distance."""
    S = np.eye(4)
    for dmax in conf["refine_dists_m"] if lidar is not None else [None]:
        for _ in range(int(conf["gauge_iterations"])):
            J, r = gcp_jacobian(rec, views, c, S)
            A = np.einsum("ki,kj->ij", J, J) / sigma_px**2
            b = -np.einsum("ki,k->i", J, r) / sigma_px**2
            if lidar is not None:
                xyz, q = lidar
                Al, bl, _, _ = point_to_plane_system(_thin(apply_sim3(S, xyz), float(conf["refine_voxel_m"])),
                                                     q.lidar, q.normals, q.tree, float(dmax),
                                                     float(conf["refine_sigma_lidar_m"]),
                                                     float(conf["gauge_tukey"]), c=c)  # fmt: skip
                A, b = Al + A, bl + b
            x = np.linalg.lstsq(A, b, rcond=None)[0]
            S = _sim3_step(x, c) @ S
            if np.linalg.norm(x) < 1e-10:
                break
    return S


def _chi2(rec, views, c, S, sigma_px) -> float:
    _, r = gcp_jacobian(rec, views, c, S)
    return float(np.einsum("i,i->", r, r)) / sigma_px**2


def joint_gauge(rec, q: QaInputs, conf: dict, *, min_gcps: int = 3) -> dict:
    """Move the world-frame model ``rec`` (in place) by the similarity that the GCPs and the
    LiDAR together give (module docstring), or leave it where the GCPs hold it; a report."""
    from scipy.stats import chi2

    views = gcp_views(q)
    n_gcps = len({tuple(X) for _, _, X in views})
    pids = [int(p) for p in q.point_ids if rec.exists_point3D(int(p))]
    if n_gcps < min_gcps or not pids or q.tree is None:
        return {"ran": False, "why": f"{n_gcps} GCPs seen twice ({min_gcps} needed) and {len(pids)} SfM points"}
    c = np.mean([X for _, _, X in views], axis=0)
    # The GCP-held gauge (the adjustment's, up to its robust loss) and the observations' pixel
    # noise there, floored so that a handful of lucky observations cannot outweigh the rest.
    S_gcp = _fit(rec, views, c, conf)
    _, r0 = gcp_jacobian(rec, views, c, S_gcp)
    dof = max(len(r0) - 7, 1)
    sigma_px = max(float(np.sqrt(np.einsum("i,i->", r0, r0) / dof)), float(conf["gauge_min_sigma_px"]))
    xyz = np.array([rec.points3D[p].xyz for p in pids])
    S = _fit(rec, views, c, conf, sigma_px, lidar=(xyz, q))
    d_chi2 = _chi2(rec, views, c, S, sigma_px) - _chi2(rec, views, c, S_gcp, sigma_px)
    limit = float(chi2.ppf(float(conf["gauge_chi2_p"]), 7))
    C = np.array([rec.images[i].projection_center() for i in sorted(rec.reg_image_ids())])
    moved = np.linalg.norm(apply_sim3(S, C) - C, axis=1)
    rep = {"ran": True, "gcps": n_gcps, "gcp_observations": int(len(r0) // 2), "gcp_sigma_px": sigma_px,
           "lidar_points": len(pids), "gcp_chi2_rise": d_chi2, "gcp_chi2_limit": limit,
           "accepted": bool(d_chi2 <= limit), "camera_shift_median_m": float(np.median(moved)),
           "camera_shift_max_m": float(np.max(moved))}  # fmt: skip
    if rep["accepted"]:
        rec.transform(pycolmap_sim3(S))
    else:
        rep["why"] = (f"the LiDAR would move the cameras {rep['camera_shift_median_m']:.3f} m (median), "
                      f"raising the GCPs' chi-square by {d_chi2:.1f} > {limit:.1f}: kept the GCP-held gauge")  # fmt: skip
    return rep
