"""Quality checks of the dense reconstruction: the paper's LiDAR roof check and, where ground
truth exists (synthetic world), dense depth against GT depth."""

from __future__ import annotations

import numpy as np

from ..geo.lidar import read_lidar
from ..metrics import compute_metrics, valid_mask

__all__ = ["read_lidar_points", "lidar_check", "observed_by_views", "depth_vs_gt", "distance_stats",
           "summarize_depth_vs_gt"]  # fmt: skip


def read_lidar_points(paths, *, classes=(6,), shift=(0.0, 0.0, 0.0), bbox=None, to_crs=None, las_crs=None,
                      chunk_size: int = 2_000_000) -> np.ndarray:  # fmt: skip
    """Points (N, 3) of the given ASPRS ``classes`` (default roofs) from LAS/LAZ files, minus the
    global ``shift`` (world frame), optionally cropped to ``bbox`` = (min xyz, max xyz) in the
    world frame: :func:`uavid3d.geo.lidar.read_lidar`, which reprojects x, y from the tiles' CRS
    (``las_crs``, else their headers) to ``to_crs`` as the georeg stage reads them."""
    b = None if bbox is None else (*np.asarray(bbox[0]), *np.asarray(bbox[1]))
    return read_lidar(paths, classes=classes, shift=shift, bbox=b, to_crs=to_crs, las_crs=las_crs,
                      chunk=chunk_size)[0]  # fmt: skip


def distance_stats(d, *, unit: str = "", percentiles=(80,), below=(0.35,), above=(1.0,),
                   empty_keys: bool = True) -> dict:  # fmt: skip
    """Summary of distances: ``n``, ``mean``, ``median``, ``p<q>`` for each percentile (these
    with ``unit`` appended, e.g. ``median_m``), ``frac_below_<t>`` / ``frac_above_<t>``.
    Without distances: ``n`` 0 and, with ``empty_keys``, every other key None.

    The defaults are the roof check's: frac_above_1 catches surfaces that changed between the
    LiDAR and the video (a building gone, a tree grown over a roof); they pull the mean, not
    the median."""
    d = np.asarray(d, dtype=np.float64)
    keys = [f"mean{unit}", f"median{unit}", *(f"p{q}{unit}" for q in percentiles),
            *(f"frac_below_{t:g}" for t in below), *(f"frac_above_{t:g}" for t in above)]
    if len(d) == 0:
        return {"n": 0, **dict.fromkeys(keys if empty_keys else [])}
    vals = [float(d.mean()), float(np.median(d)), *(float(np.percentile(d, q)) for q in percentiles),
            *(float((d < t).mean()) for t in below), *(float((d > t).mean()) for t in above)]
    return {"n": int(len(d)), **dict(zip(keys, vals, strict=True))}


def observed_by_views(points: np.ndarray, views, *, tol: float = 0.02) -> np.ndarray:
    """Which points the dense labels observe: in some view the point falls on a labelled pixel
    and is not hidden behind that label (z <= label * (1 + tol)). ``views``: iterable of
    (camera, cam_from_world, depth label). A LiDAR roof above reconstructed ground (a building
    gone since the scan) is observed and counts as the error it is; a roof out of every view or
    hidden behind reconstructed surfaces is not."""
    from ..camera import transform_points

    seen = np.zeros(len(points), bool)
    for cam, T, depth in views:
        pc = transform_points(T, points)
        z = pc[:, 2]
        front = z > 1e-6
        uv = cam.project(np.where(front[:, None], pc, 1.0))
        u, v = np.floor(uv[:, 0]), np.floor(uv[:, 1])
        ins = front & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        lab = np.zeros(len(points), np.float32)
        lab[ins] = depth[v[ins].astype(np.int64), u[ins].astype(np.int64)]
        seen |= ins & (lab > 0) & (z <= lab * (1 + tol))
    return seen


def lidar_check(cloud: np.ndarray, lidar: np.ndarray, *, views=None, k: int = 8,
                max_xy_gap: float = 1.0, workers: int = 2) -> dict:  # fmt: skip
    """Distances from stable LiDAR points (roofs, class 6) to the reconstruction, as in the
    paper (mean 0.211 m, median 0.149 m, 80 % < 0.35 m on real data).

    Which LiDAR points count: with ``views`` (camera, pose, dense label per frame) the points
    the labels observe (:func:`observed_by_views`); without, the points with a reconstructed
    point within ``max_xy_gap`` metres in plan view. Two distances per point:

    * ``point_to_cloud``: to the nearest reconstructed point (CloudCompare C2C), biased upwards
      by the cloud's sampling;
    * ``point_to_surface``: to the plane fitted to its ``k`` nearest reconstructed points
      (C2C with a local plane model), the nearest point where the fit is degenerate. The
      headline number.
    """
    from scipy.spatial import cKDTree

    cloud = np.asarray(cloud, dtype=np.float64)
    lidar = np.asarray(lidar, dtype=np.float64)
    res = {"n_lidar": int(len(lidar)), "n_cloud": int(len(cloud)),
           "selection": "observed by the dense labels" if views is not None
           else f"reconstructed point within {max_xy_gap} m in plan view"}  # fmt: skip
    if len(lidar) == 0 or len(cloud) < k:
        res.update(n_used=0, point_to_cloud=distance_stats([]), point_to_surface=distance_stats([]))
        return res
    if views is not None:
        L = lidar[observed_by_views(lidar, views)]
    else:
        dxy, _ = cKDTree(cloud[:, :2]).query(lidar[:, :2], k=1, workers=workers)
        L = lidar[dxy <= max_xy_gap]
    if len(L) == 0:
        res.update(n_used=0, point_to_cloud=distance_stats([]), point_to_surface=distance_stats([]))
        return res
    dist, idx = cKDTree(cloud).query(L, k=k, workers=workers)
    nn = dist[:, 0]
    nb = cloud[idx]  # (M, k, 3)
    c = nb.mean(axis=1)
    X = nb - c[:, None]
    cov = np.einsum("mki,mkj->mij", X, X) / k
    w, v = np.linalg.eigh(cov)
    normal = v[:, :, 0]
    plane = np.abs(((L - c) * normal).sum(axis=1))
    # Degenerate (linear) neighbourhoods or a point far off the patch: use the nearest point.
    planar = (w[:, 1] > 4 * w[:, 0]) & (nn < 1.0)
    surf = np.where(planar, np.minimum(plane, nn), nn)
    res.update(n_used=int(len(L)), point_to_cloud=distance_stats(nn),
               point_to_surface=distance_stats(surf))  # fmt: skip
    return res


def depth_vs_gt(pred: np.ndarray, gt: np.ndarray, depth_range=(30.0, 150.0)) -> dict:
    """Dense depth against GT inside ``depth_range``: coverage (labelled pixels / GT pixels in
    range) and the metrics on the labelled ones."""
    lo, hi = depth_range
    v = valid_mask(gt, min_depth=lo, max_depth=hi)
    have = v & (pred > 0)
    out = {"coverage": float(have.sum() / max(v.sum(), 1)), "n_gt": int(v.sum())}
    if have.any():
        m = compute_metrics(np.where(have, pred, 1.0), gt, min_depth=lo, max_depth=hi, mask=have)
        out.update(m)
    return out


def summarize_depth_vs_gt(rows: list[dict]) -> dict | None:
    """Mean and worst frame of :func:`depth_vs_gt` rows; AbsRel and δ̄1 over the frames that
    have labels, coverage over all (an empty map counts as 0). None without labelled frames."""
    lab = [r for r in rows if "abs_rel" in r]
    if not lab:
        return None
    return {"frames": len(rows),
            "abs_rel": float(np.mean([r["abs_rel"] for r in lab])),
            "abs_rel_max_frame": float(np.max([r["abs_rel"] for r in lab])),
            "fine_delta1": float(np.mean([r["fine_delta1"] for r in lab])),
            "coverage": float(np.mean([r["coverage"] for r in rows])),
            "coverage_min_frame": float(np.min([r["coverage"] for r in rows]))}  # fmt: skip
