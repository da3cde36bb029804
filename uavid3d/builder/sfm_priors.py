"""The sfm stage's camera-position priors: the flight log's positions for the mapper (see
:mod:`.sfm`, step 3) and the pose-prior bundle adjustment that holds a global model by them.

The incremental mapper takes the priors from the database (:func:`write_priors` into the map
step's own copy); pycolmap 4.2.1's global mapper has no prior term, so its model is aligned
onto them and adjusted with ``create_pose_prior_bundle_adjuster`` afterwards.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .common import adjustment_options

__all__ = ["uses_priors", "pose_priors", "write_priors", "prior_bundle_adjustment"]


def uses_priors(recipe, conf: dict) -> bool:
    """Whether the mapping of ``recipe`` with ``conf`` is held by flight-log priors."""
    mode = conf["pose_priors"]
    has_log = recipe.georef is not None and recipe.georef.flightlog is not None
    if mode == "flightlog" and not has_log:
        raise InputError(f"{recipe.name}: sfm.pose_priors is 'flightlog' but the recipe has no georef.flightlog")
    return mode == "flightlog" or (mode == "auto" and has_log)


def pose_priors(recipe, frames_info: dict, conf: dict) -> dict | None:
    """The mapper's camera-position priors (``conf["pose_priors"]``): the flight log's position
    of each frame in the scene CRS, minus their centre rounded to 100 m (a local frame that
    keeps COLMAP's coordinates small), ``{image name: [x, y, z]}``; None without priors."""
    from .georeg_init import flightlog_positions

    if not uses_priors(recipe, conf):
        return None
    pos = flightlog_positions(recipe, frames_info, np.zeros(3))
    if not pos:
        raise InputError(f"{recipe.name}: no sampled frame has a flight-log position (check georef.flightlog: "
                         "the files' image names, frame numbers or time offset)")  # fmt: skip
    c = np.round(np.mean(list(pos.values()), axis=0) / 100.0) * 100.0
    return {n: [float(v) for v in p - c] for n, p in sorted(pos.items())}


def _prior(data_id, xyz, cov: np.ndarray):
    import pycolmap

    return pycolmap.PosePrior(corr_data_id=data_id, position=np.asarray(xyz, dtype=np.float64),
                              position_covariance=cov, coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN)


def write_priors(db_path: str, priors: dict, sigma: np.ndarray) -> None:
    """One Cartesian position prior per image of the database that has one."""
    import pycolmap

    cov = np.diag(sigma**2)
    db = pycolmap.Database.open(db_path)
    try:
        db.clear_pose_priors()
        for im in sorted(db.read_all_images(), key=lambda im: im.image_id):
            p = priors.get(im.name)
            if p is not None:
                db.write_pose_prior(_prior(im.data_id, p, cov))
    finally:
        db.close()


def prior_bundle_adjustment(rec, priors: dict, sigma, ransac_m: float, *, refine_intrinsics: bool = False) -> dict:
    """Align ``rec`` onto the camera-position ``priors`` (``{image name: xyz}``; a robust Sim3,
    inliers within ``ransac_m``) and adjust it with pycolmap's pose-prior bundle adjuster:
    reprojection (Cauchy, 1 px) plus each prior's Mahalanobis distance (``sigma`` per axis),
    in place. For models whose mapper had no prior term (the global one)."""
    import pycolmap

    cov = np.diag(np.asarray(sigma, dtype=np.float64) ** 2)
    ims = [rec.images[iid] for iid in sorted(rec.reg_image_ids())]
    pp = [_prior(im.data_id, priors[im.name], cov) for im in ims if im.name in priors]
    if len(pp) < 3:
        return {"adjusted": False, "why": f"{len(pp)} registered frames have a prior (3 needed)"}
    cfg = pycolmap.BundleAdjustmentConfig()
    for iid in sorted(rec.reg_image_ids()):
        cfg.add_image(iid)
    if not refine_intrinsics:
        for cid in sorted(rec.cameras):
            cfg.set_constant_cam_intrinsics(cid)
    opts = adjustment_options(refine_intrinsics=refine_intrinsics)
    po = pycolmap.PosePriorBundleAdjustmentOptions()
    po.alignment_ransac.max_error = float(ransac_m)
    po.alignment_ransac.random_seed = 0
    po.ceres.prior_position_loss_function_type = pycolmap.LossFunctionType.CAUCHY
    summary = pycolmap.create_pose_prior_bundle_adjuster(opts, po, cfg, pp, rec).solve()
    rec.update_point_3d_errors()
    res = np.array([np.linalg.norm(rec.images[iid].projection_center() - priors[rec.images[iid].name])
                    for iid in sorted(rec.reg_image_ids()) if rec.images[iid].name in priors])  # fmt: skip
    return {"adjusted": True, "termination": str(getattr(summary, "termination_type", "")).split(".")[-1],
            "prior_residual_median_m": float(np.median(res)), "prior_residual_max_m": float(np.max(res))}  # fmt: skip
