"""Similarities and cloud registration for the georeg stage: 4x4 Sim3 helpers, statistical
outlier removal, coarse-to-fine scaled ICP (open3d) and the robust point-to-plane refinement."""

from __future__ import annotations

import numpy as np

__all__ = ["sim3_matrix", "sim3_from_matrix", "apply_sim3", "pycolmap_sim3", "sim3_to_matrix",
           "statistical_outlier_removal", "scaled_icp", "lidar_normals", "robust_refine", "refine_cost"]  # fmt: skip


def sim3_matrix(scale: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = scale * np.asarray(R)
    M[:3, 3] = t
    return M


def sim3_from_matrix(M: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, R, t) of a 4x4 similarity (the scale is the cube root of det). A linear part
    with det <= 0 (a collapsed or mirrored estimate) is no similarity: ValueError."""
    A = np.asarray(M)[:3, :3]
    det = float(np.linalg.det(A))
    if not det > 0:  # also catches NaN
        raise ValueError(f"not a similarity: the determinant of the linear part is {det:g}")
    s = float(np.cbrt(det))
    U, _, Vt = np.linalg.svd(A / s)
    R = U @ Vt
    return s, R, np.asarray(M)[:3, 3].copy()


def apply_sim3(M, pts):
    return pts @ M[:3, :3].T + M[:3, 3]


def pycolmap_sim3(M):
    import pycolmap

    s, R, t = sim3_from_matrix(M)
    return pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t)


def sim3_to_matrix(sim) -> np.ndarray:
    M = np.eye(4)
    M[:3, :4] = np.asarray(sim.matrix())
    return M


def _o3d_cloud(pts):
    import open3d as o3d

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.ascontiguousarray(pts, dtype=np.float64))
    return pc


def statistical_outlier_removal(pts: np.ndarray, neighbors: int = 20, std_ratio: float = 2.0) -> np.ndarray:
    """Indices of the points kept by open3d's statistical outlier removal (CloudCompare SOR:
    mean distance to ``neighbors`` nearest points within mean + ``std_ratio`` sigma)."""
    if len(pts) <= neighbors:
        return np.arange(len(pts))
    _, idx = _o3d_cloud(pts).remove_statistical_outlier(nb_neighbors=int(neighbors), std_ratio=float(std_ratio))
    return np.sort(np.asarray(idx, dtype=np.int64))


def scaled_icp(src: np.ndarray, tgt: np.ndarray, init: np.ndarray, *, voxels, max_corr_factor=2.5,
               iterations=40, progress=None, with_scaling: bool = True,
               min_scale_ratio: float = 0.05) -> tuple[np.ndarray, list[dict]]:  # fmt: skip
    """Coarse-to-fine scaled ICP (open3d point-to-point with scaling) of ``src`` onto ``tgt`` from
    ``init`` (4x4 similarity). Returns the similarity and one report per level (voxel, max
    correspondence distance, fitness, inlier RMSE, scale).

    A level whose estimate collapses (scale at most ``min_scale_ratio`` times the level's start,
    or det <= 0) is rejected and ends the coarse-to-fine run with the estimate before it: with
    scaling free, point-to-point ICP can shrink a cloud onto a small part of the target, which
    a flat, low-structure scene allows (seen on the synthetic flat-shallow scene: 4.0 -> 1.7
    -> 0.78 -> 0.22 -> 0 over four levels); the caller's scale check then decides."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src_pc, tgt_pc = _o3d_cloud(src), _o3d_cloud(tgt)
    T = np.asarray(init, dtype=np.float64).copy()
    levels = []
    for v in voxels:
        s_d = src_pc.voxel_down_sample(v / 2) if v > 1.0 else src_pc
        t_d = tgt_pc.voxel_down_sample(v / 2) if v > 0.5 else tgt_pc
        dist = max_corr_factor * v
        res = reg.registration_icp(
            s_d, t_d, dist, T, reg.TransformationEstimationPointToPoint(with_scaling=with_scaling),
            reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=iterations),
        )  # fmt: skip
        level = {"voxel_m": v, "max_corr_m": dist, "fitness": round(float(res.fitness), 9)}
        if res.fitness > 0:  # no correspondence at all leaves the estimate where it was
            # open3d sums with TBB in a thread-dependent order: the last bits differ between
            # runs. Rounding far below any physical meaning keeps builds byte-identical.
            new = np.round(np.asarray(res.transformation), 9)
            det, det0 = np.linalg.det(new[:3, :3]), np.linalg.det(T[:3, :3])
            if det > min_scale_ratio**3 * det0:
                T = new
            else:
                level["rejected"] = (f"the estimate collapsed (det {det:.3g} from {det0:.3g}); "
                                     "coarse-to-fine stopped at the level before")  # fmt: skip
        if "rejected" not in level:
            level.update({"inlier_rmse_m": round(float(res.inlier_rmse), 9), "scale": sim3_from_matrix(T)[0],
                          "kind": ("scaled" if with_scaling else "rigid") + " point-to-point (open3d)"})  # fmt: skip
        levels.append(level)
        if progress:
            progress(level)
        if "rejected" in level:
            break
    return T, levels


def lidar_normals(pts: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """Unit normals of a LiDAR cloud (open3d: PCA of the neighbours within ``radius``)."""
    import open3d as o3d

    pc = _o3d_cloud(pts)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    return np.asarray(pc.normals)


def robust_refine(src: np.ndarray, tgt: np.ndarray, tgt_normals: np.ndarray, init: np.ndarray, *,
                  gcp_src=None, gcp_tgt=None, dists=(2.0, 1.0, 0.5), sigma_lidar=0.1, sigma_gcp=0.05,
                  tukey=3.0, voxel=1.0, iterations=15, scale=True, tree=None,
                  anchors="GCPs") -> tuple[np.ndarray, dict]:  # fmt: skip
    """Robust refinement of a similarity: Gauss-Newton on point-to-plane distances from ``src``
    (model frame) to the LiDAR (``tgt`` with normals), Tukey-weighted at ``tukey`` sigma, plus
    the GCPs as point constraints when given.

    Why not the open3d ICP alone: on flat ground the LiDAR pins height and tilt but hardly the
    horizontal position (only walls and roof edges do, and an airborne scan samples walls on
    one side only), so point-to-point ICP drifted 0.2 m sideways on the synthetic scenes while
    the GCPs alone were within 0.1 m. Here the LiDAR residuals are thinned to one per
    ``voxel`` (neighbouring points share their errors) and weighted by ``sigma_lidar``, the
    GCPs by ``sigma_gcp``, so each source decides the directions it actually measures.
    ``sigma_gcp`` may be per axis (x, y, z): the flight log's camera positions are such point
    constraints too (``anchors`` names them in the report), metres sideways, loose in height.
    ``scale=False`` keeps the scale (a rigid refinement).

    Gauss-Newton on a few residuals can take a step along a direction nothing measures and
    leave the LiDAR altogether; the robust cost (:func:`refine_cost`) is compared before and
    after and the start kept when the refinement made it worse (``rejected`` says so)."""
    from scipy.spatial import cKDTree

    tree = tree or cKDTree(tgt)
    M = np.asarray(init, dtype=np.float64).copy()
    use_gcp = gcp_src is not None and len(gcp_src) > 0
    sg = [float(v) for v in np.broadcast_to(np.asarray(sigma_gcp, dtype=np.float64), (3,))]
    n_used = 0
    for dmax in dists:
        for _ in range(iterations):
            A, b, c, n_used = point_to_plane_system(_thin(apply_sim3(M, src), voxel), tgt, tgt_normals, tree,
                                                    dmax, sigma_lidar, tukey)  # fmt: skip
            if use_gcp:
                Gp = apply_sim3(M, gcp_src)
                gc = Gp - c
                for ax in range(3):
                    e = np.zeros(3)
                    e[ax] = 1.0
                    Jg = np.c_[np.cross(gc, e), np.tile(e, (len(gc), 1)), gc[:, ax]] / sg[ax]
                    A += Jg.T @ Jg
                    b -= Jg.T @ ((Gp - gcp_tgt)[:, ax] / sg[ax])
            if not scale:
                A, b = A[:6, :6], b[:6]
            x = np.linalg.lstsq(A, b, rcond=None)[0]
            sig = x[6] if scale else 0.0
            U = np.eye(4)
            U[:3, :3] = (1 + sig) * _rotvec(x[:3])
            U[:3, 3] = c + x[3:6] - U[:3, :3] @ c
            M = U @ M
            if np.linalg.norm(x) < 1e-9:
                break
    kind = "robust point-to-plane (Tukey)" + (f" + {anchors}" if use_gcp else "")
    rep = {"kind": kind, "refines": "similarity" if scale else "rigid", "lidar_residuals": n_used,
           ("gcps" if anchors == "GCPs" else "anchors"): int(len(gcp_src)) if use_gcp else 0,
           "sigma_lidar_m": sigma_lidar, "sigma_gcp_m": sigma_gcp, "voxel_m": voxel, "max_corr_m": list(dists)}  # fmt: skip
    cost = {"dmax": dists[-1], "sigma_lidar": sigma_lidar, "tukey": tukey, "voxel": voxel, "tree": tree,
            "points": (gcp_src, gcp_tgt, sg) if use_gcp else None}  # fmt: skip
    c0, c1 = refine_cost(init, src, tgt, tgt_normals, **cost), refine_cost(M, src, tgt, tgt_normals, **cost)
    if not c1 <= c0:  # also a NaN step
        rep["rejected"] = f"robust cost rose from {c0:.4g} to {c1:.4g}; kept the start"
        M = np.asarray(init, dtype=np.float64).copy()
    return M, {**rep, "scale": sim3_from_matrix(M)[0]}


def point_to_plane_system(P, tgt, tgt_normals, tree, dmax: float, sigma: float, tukey: float, c=None):
    """(A, b, c, used): the Tukey-weighted Gauss-Newton system of the point-to-plane distances
    of points ``P`` to the plane of their nearest ``tgt`` point within ``dmax`` (residuals over
    ``sigma``, Tukey at ``tukey``), in a similarity's 7 parameters (rotation vector,
    translation, log scale) about ``c`` (default: the centroid of the points in range), and
    how many residuals carry weight."""
    dd, nn = tree.query(P, distance_upper_bound=dmax, workers=1)
    ok = np.isfinite(dd)
    P, q, n = P[ok], tgt[nn[ok]], tgt_normals[nn[ok]]
    if c is None:
        c = P.mean(0) if len(P) else np.zeros(3)
    pc = P - c
    r = np.einsum("ij,ij->i", P - q, n) / sigma
    w = np.where(np.abs(r) < tukey, (1 - (r / tukey) ** 2) ** 2, 0.0)
    J = np.c_[np.cross(pc, n), n, np.einsum("ij,ij->i", n, pc)] / sigma
    return (J * w[:, None]).T @ J, -(J * w[:, None]).T @ r, c, int((w > 0).sum())


def refine_cost(M, src, tgt, tgt_normals, *, dmax, sigma_lidar, tukey, voxel, tree, points=None) -> float:
    """The robust refinement's cost at ``M``: Tukey's rho of the point-to-plane residuals (one
    per ``voxel``; a point with no LiDAR within ``dmax`` counts as a full outlier) plus half the
    squared, sigma-scaled residuals of the point constraints ``points`` = (src, tgt, sigma_xyz)."""
    P = _thin(apply_sim3(M, src), voxel)
    dd, nn = tree.query(P, distance_upper_bound=dmax, workers=1)
    ok = np.isfinite(dd)
    r = np.full(len(P), np.inf)
    r[ok] = np.einsum("ij,ij->i", P[ok] - tgt[nn[ok]], tgt_normals[nn[ok]]) / sigma_lidar
    inl = np.abs(r) < tukey
    cost = tukey**2 / 6 * (np.sum(1 - (1 - (r[inl] / tukey) ** 2) ** 3) + np.sum(~inl))
    if points is not None:
        cost += 0.5 * float(np.sum(((apply_sim3(M, points[0]) - points[1]) / np.asarray(points[2])) ** 2))
    return float(cost)


def _thin(P: np.ndarray, voxel: float) -> np.ndarray:
    """One point per ``voxel`` (the first in input order); all of them for ``voxel`` 0."""
    if not voxel:
        return P
    _, first = np.unique(np.floor(P / voxel).astype(np.int64), axis=0, return_index=True)
    return P[np.sort(first)]


def _rotvec(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
