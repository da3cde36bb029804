"""Stage ``georeg``: the SfM model in the scene's projected CRS minus its global shift.

Pipeline (the paper aligned to LiDAR with manual correspondences, then ICP; here the
correspondences come from GCPs or the flight log):

1. **initial similarity**

   * GCPs (OpenDroneMap ``gcp_list.txt``: a CRS line, then ``geo_x geo_y geo_z im_x im_y
     image_name [gcp_name]``): every GCP seen in two or more registered frames is triangulated
     in the model (``pycolmap.estimate_triangulation``), then
     ``pycolmap.estimate_sim3d_robust`` (LO-RANSAC) maps model -> world;
   * otherwise the flight log (GPS per frame): camera centres -> GPS positions. A straight
     flight line leaves the roll about the line free (the Sim3 from positions alone is
     degenerate), so in that case the roll comes from the ground: the SfM cloud's plane normal
     is mapped to world up.

2. **statistical outlier removal** of the SfM cloud (open3d, like CloudCompare's SOR).
3. **coarse-to-fine scaled ICP** (open3d point-to-point with scaling; SfM as source, LiDAR as
   target, which is the direction that converges), on a cloud restricted to stable classes
   (e.g. ground 2, roofs 6): the LiDAR is older than the video, vegetation and cars change.
4. **robust refinement**: Gauss-Newton on point-to-plane distances to the LiDAR with a Tukey
   kernel (no open3d estimator does scale and a robust kernel at once, so it is written here),
   thinned to one residual per voxel, with the GCPs as point constraints when there are any:
   the LiDAR fixes height, tilt and scale, the GCPs the horizontal position that flat ground
   leaves loose (``refine_scale: false`` makes it a rigid refinement).
5. **residuals**: SfM->LiDAR distances (mean, median, 80th/95th percentile), GCP residuals,
   flight-log residuals, and each camera's height above the LiDAR ground (AGL).

The LiDAR is read with :func:`uavid3d.geo.lidar.read_lidar` (in chunks, cropped to the area of
the reconstruction); the similarity and cloud helpers live in :mod:`.icp`, the initial
alignment in :mod:`.georeg_init`.

Outputs: ``model/`` (COLMAP binary in world coordinates), ``georeg.json``, ``inliers.npy``
(ids of the SfM points that survived the outlier removal).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geo.crs import parse_crs, same_crs
from ..geo.gcp import read_gcp_file
from ..geo.lidar import lidar_bounds, lidar_crs, read_lidar
from ..mvs.qa import distance_stats
from ..store import atomic_write_bytes, atomic_write_json
from . import georeg_qa
from .georeg_ba import gcp_bundle_adjustment
from .georeg_gauge import joint_gauge
from .georeg_init import flightlog_init, gcp_init
from .icp import (
    apply_sim3,
    lidar_normals,
    pycolmap_sim3,
    robust_refine,
    scaled_icp,
    sim3_from_matrix,
    statistical_outlier_removal,
)

__all__ = ["PRESETS", "main", "resolve_shift", "lidar_crs", "read_gcp_file"]
# lidar_crs and read_gcp_file live in uavid3d.geo; re-exported for the recipe's input checks.

# Which SfM points take part (also without georeferencing: the sparse stage reads inliers.npy).
_POINTS = {"min_track_length": 3, "max_reproj_error": 2.0, "sor_neighbors": 20, "sor_std_ratio": 2.0}
PRESETS = {
    # GCPs (or the flight log) for the start, then ICP to the LiDAR.
    "gcp-icp": {
        "icp_voxels": [8.0, 4.0, 2.0, 1.0, 0.5, 0.25],
        "icp_max_corr_factor": 2.5,
        "icp_iterations": 40,
        "icp_max_scale_change": 0.05,
        "icp_after_flightlog": False,
        "refine_scale": True,
        "refine_dists_m": [2.0, 1.0, 0.5],
        "refine_sigma_lidar_m": 0.1,
        "refine_sigma_gcp_m": 0.05,
        # The flight log's camera positions hold the refinement where no GCPs do (x, y, z: GPS
        # is metres sideways; its altitude has a bias the LiDAR measures better).
        "refine_sigma_flightlog_m": [3.0, 3.0, 10.0],
        "refine_voxel_m": 1.0,
        "refine_max_scale_change": 0.02,
        # The final bundle adjustment held by the GCPs (georeg_ba): Cauchy loss scale.
        "ba_loss_scale_px": 1.0,
        # Then, with "joint", the model's gauge from the GCPs and the LiDAR together (georeg_gauge),
        # kept where the GCPs' chi-square rises by at most this quantile of chi2(7). Not the
        # default: over the README's 20 geometry builds it helped flat-urban and hurt
        # hilly-mixed (docs/conventions.md, "Geometry QA"); "gcp" keeps the adjustment's gauge.
        "gauge": "gcp",
        "gauge_chi2_p": 0.99,
        "gauge_min_sigma_px": 0.3,
        "gauge_iterations": 15,
        "gauge_tukey": 3.0,
        # The per-frame LiDAR offsets of the checks are measured on the SfM points seen under at
        # least this triangulation angle, where a frame has enough of them (georeg_qa).
        "qa_min_tri_angle_deg": 8.0,
        **_POINTS,
        "gcp_ransac_m": 1.0,
        "flightlog_ransac_m": 6.0,
        "lidar_margin_m": 40.0,
        "max_init_offset_m": 20.0,
        "agl_radius_m": 5.0,
        # QA warnings (the build goes on; the report and the log name them): a bent or
        # mis-registered SfM model shows up as a large residual to the LiDAR, a scale the
        # scaled ICP wants to move, or most GCPs disagreeing with the similarity.
        "warn_residual_m": 1.0,
    },
    # No georeferencing: the model stays in its SfM frame (unknown scale); for debugging.
    "none": dict(_POINTS),
}


def _residual_stats(d) -> dict:
    """SfM -> LiDAR distance summary as georeg.json writes it (``mean_m``, ``p95_m``, ...)."""
    return distance_stats(d, unit="_m", percentiles=(80, 95), below=(), above=(), empty_keys=False)


def resolve_shift(recipe) -> np.ndarray:
    """The scene's global shift: the recipe's, or (``auto``) the LiDAR's (or GCPs') centre
    rounded to 1 km in x/y and 0 in z, so it is the same on every run."""
    gs = recipe.location.global_shift
    if gs != "auto":
        return np.asarray(gs, dtype=np.float64)
    g = recipe.georef
    if g.lidar is not None:
        lo, hi = lidar_bounds(recipe.resolve_glob(g.lidar.files), to_crs=recipe.location.crs,
                              las_crs=_declared_lidar_crs(recipe))  # fmt: skip
        c = (lo + hi) / 2
    elif g.gcp is not None:
        c = np.mean([r["geo"] for r in read_gcp_file(recipe.resolve(g.gcp.file)).rows], axis=0)
    else:
        return np.zeros(3)
    return np.array([np.round(c[0] / 1000) * 1000, np.round(c[1] / 1000) * 1000, 0.0])


def _declared_lidar_crs(recipe):
    """``georef.lidar.crs`` as a pyproj CRS (None: the tiles' own, from their headers)."""
    crs = recipe.georef.lidar.crs if recipe.georef.lidar is not None else None
    return None if crs is None else parse_crs(crs, f"{recipe.name}: georef.lidar.crs")


def main(conf: dict, recipe, frames_dir: Path, sfm_dir: Path, out: Path, overwrite: bool = False,
         *, checkpoint=None, progress=None) -> Path:  # fmt: skip
    """Georeference the ``sfm`` model; returns ``out/georeg.json``."""
    import pycolmap

    from .frames import read_frames_json

    out = Path(out)
    if (out / "georeg.json").exists() and not overwrite:
        return out / "georeg.json"
    out.mkdir(parents=True, exist_ok=True)
    run = _Run(conf, recipe, checkpoint or (lambda: None), progress or (lambda msg: None))
    run.frames_info = read_frames_json(frames_dir)
    run.sfm_info = json.loads((Path(sfm_dir) / "sfm.json").read_text())
    run.rec = pycolmap.Reconstruction(str(Path(sfm_dir) / "model"))
    run.shift = resolve_shift(recipe)
    g = recipe.georef
    run.report = {"crs": recipe.location.crs, "global_shift": [float(v) for v in run.shift],
                  "vertical_datum": recipe.location.vertical_datum, "preset": g.preset}  # fmt: skip
    ids, xyz = run.select_points()
    if g.preset == "none":
        M = np.eye(4)
        run.report["note"] = "no georeferencing: SfM frame, arbitrary scale"
    else:
        M = run.georeference(xyz)
        run.rec.transform(pycolmap_sim3(M))
        run.check_geometry(ids)
    _write(out, run.rec, M, ids, run.report)
    return out / "georeg.json"


class _Run:
    """One georeg run: the inputs, the report being filled, and the steps of :func:`main`."""

    def __init__(self, conf, recipe, tick, say):
        self.conf, self.recipe, self.tick, self.say = conf, recipe, tick, say
        self.gcp_pts = self.fl_pts = None
        self.icp_scale_change = None

    def select_points(self) -> tuple[np.ndarray, np.ndarray]:
        """SfM points that qualify for alignment (and, later, for sparse depth): long enough
        tracks, small reprojection error, kept by the outlier removal. (ids, xyz)."""
        rec, conf = self.rec, self.conf
        ids = np.array(sorted(rec.points3D), dtype=np.int64)
        xyz = np.array([rec.points3D[i].xyz for i in ids]) if len(ids) else np.zeros((0, 3))
        tl = np.array([rec.points3D[i].track.length() for i in ids])
        err = np.array([rec.points3D[i].error for i in ids])
        good = (tl >= conf["min_track_length"]) & (err <= conf["max_reproj_error"])
        keep = np.flatnonzero(good)[statistical_outlier_removal(xyz[good], conf["sor_neighbors"],
                                                                conf["sor_std_ratio"])]  # fmt: skip
        self.report["sor"] = {"points": int(len(ids)), "track_and_error_ok": int(good.sum()),
                              "kept": int(len(keep))}  # fmt: skip
        self.tick()
        return ids[keep], xyz[keep]

    def georeference(self, xyz) -> np.ndarray:
        """Initial similarity, ICP to the LiDAR, robust refinement, residuals; the final Sim3."""
        M = self.initial_alignment()
        start = apply_sim3(M, xyz)
        L, C, stable, tree_all = self.lidar_near(start)
        self._L, self._C = L, C
        src_ok = self.check_start(start, L, stable, tree_all)
        if self.report["init"]["method"] == "flightlog" and not self.conf["icp_after_flightlog"]:
            # Point-to-point ICP from a GPS start on flat ground took 0.7-5 m starts to 3-10 m
            # (tiny, 10 frames, 8 scenes); the anchored refinement alone ended at ~1.5 m.
            T, levels = M, [{"skipped": "scaled ICP after a flight-log start (icp_after_flightlog: false)"}]
        else:
            T, levels = self.icp(xyz[src_ok], L[stable], M)
        M = self.refine(xyz[src_ok], L[stable], T, levels, src_ok, stable)
        self.residuals(M, xyz, src_ok, L, stable, tree_all)
        self.lidar_stable = L[stable]
        return M

    def initial_alignment(self) -> np.ndarray:
        g, report = self.recipe.georef, self.report
        M = None
        if g.gcp is not None:
            gcps = read_gcp_file(self.recipe.resolve(g.gcp.file))
            if not same_crs(gcps.crs, self.recipe.location.crs):
                raise InputError(f"{gcps.path}: line 1: GCP CRS is {gcps.crs.name}, the scene's CRS is "
                                 f"{self.recipe.location.crs} (location.crs in {self.recipe.name})")  # fmt: skip
            M, init = gcp_init(gcps, g.gcp, self.conf, self.rec, self.frames_info, self.sfm_info,
                               self.shift, g.gcp.height_offset_m)  # fmt: skip
            self.gcp_pts = (init.pop("_src", None), init.pop("_tgt", None), init.pop("_names", None))
            report["init"] = {"method": "gcp", **init}
        if M is None and g.flightlog is not None:
            M, init2 = flightlog_init(self.recipe, self.conf, self.rec, self.frames_info, self.shift)
            self.fl_pts = (init2.pop("_src", None), init2.pop("_tgt", None))
            report["init"] = {"method": "flightlog", **init2, "gcp_attempt": report.get("init")}
        if M is None:
            from .common import BuildError

            raise BuildError(f"{self.recipe.name}: georeferencing has no initial alignment: "
                             f"{(report.get('init') or {}).get('error', 'no GCPs or flight log')}")  # fmt: skip
        report["init"]["scale"] = sim3_from_matrix(M)[0]
        self.say(f"initial alignment: {report['init']['method']}, scale {report['init']['scale']:.4f}")
        self.tick()
        return M

    def lidar_near(self, src):
        """The LiDAR under the started reconstruction (plus a margin): points, classes, the
        stable-class mask and a KD-tree of all points."""
        from scipy.spatial import cKDTree

        lid, m = self.recipe.georef.lidar, self.conf["lidar_margin_m"]
        lo, hi = src.min(0) - m, src.max(0) + m
        # Reprojected from the tiles' CRS (georef.lidar.crs or their headers) to location.crs.
        L, C = read_lidar(self.recipe.resolve_glob(lid.files), shift=self.shift,
                          bbox=(lo[0], lo[1], hi[0], hi[1]), height_offset=lid.height_offset_m,
                          to_crs=self.recipe.location.crs, las_crs=_declared_lidar_crs(self.recipe))  # fmt: skip
        if len(L) == 0:
            raise InputError(f"{self.recipe.name}: no LiDAR points of {lid.files} lie under the reconstruction "
                             "after the initial alignment (wrong CRS, shift or GCPs?)")  # fmt: skip
        stable = np.isin(C, lid.classes) if lid.classes else np.ones(len(C), bool)
        return L, C, stable, cKDTree(L)

    def check_start(self, src, L, stable, tree_all) -> np.ndarray:
        """Refuse a start tens of metres off the LiDAR (a datum mismatch, not something ICP
        should bridge); the source points whose nearest LiDAR point is of a stable class."""
        init = self.report["init"]
        d0, nn = tree_all.query(src, k=1, workers=1)
        # The geoid is ~40-50 m in Europe.
        dz = np.median(src[:, 2] - L[nn, 2])
        init["median_distance_to_lidar_m"] = float(np.median(d0))
        init["median_dz_to_lidar_m"] = float(dz)
        if abs(dz) > self.conf["max_init_offset_m"]:
            raise InputError(
                f"{self.recipe.name}: after the initial alignment the reconstruction sits {dz:+.1f} m above "
                f"the LiDAR (median); the heights of the {init['method']} and of the LiDAR "
                "are in different vertical datums? Set georef.*.vertical_datum / height_offset_m."
            )
        return stable[nn] if self.recipe.georef.lidar.classes else np.ones(len(src), bool)

    def icp(self, src, tgt, M) -> tuple[np.ndarray, list]:
        """Scaled ICP from the start; rigid instead when it moves the scale too far."""
        conf, say = self.conf, self.say
        kw = {"voxels": conf["icp_voxels"], "max_corr_factor": conf["icp_max_corr_factor"],
              "iterations": conf["icp_iterations"]}  # fmt: skip

        def show(lv):
            say(f"ICP {lv['voxel_m']:g} m: rejected: {lv['rejected']}" if "rejected" in lv else
                f"ICP {lv['voxel_m']:g} m: fitness {lv['fitness']:.3f} rmse {lv['inlier_rmse_m']:.3f} "
                f"scale {lv['scale']:.5f}")  # fmt: skip

        T, levels = scaled_icp(src, tgt, M, **kw, progress=show)
        s_icp, s0 = sim3_from_matrix(T)[0], self.report["init"]["scale"]
        self.icp_scale_change = None
        if abs(s_icp / s0 - 1) > conf["icp_max_scale_change"]:
            # Flat ground with little structure leaves the scale of point-to-point ICP free (it
            # drifted by 40 % on a small synthetic scene): trust the start's scale instead.
            say(f"scaled ICP moved the scale by {s_icp / s0 - 1:+.1%}; rigid ICP from the start instead")
            T, lv2 = scaled_icp(src, tgt, M, **kw, with_scaling=False)
            levels.append({"rejected": f"scaled ICP changed the scale by {s_icp / s0 - 1:+.2%}"})
            self.icp_scale_change = s_icp / s0 - 1
            levels += lv2
        self.tick()
        return T, levels

    def refine(self, src, Ls, T, levels, src_ok, stable) -> np.ndarray:
        """Robust point-to-plane refinement (+ GCPs); kept only when the scale stays put."""
        conf = self.conf
        gcp = self.report["init"]["method"] == "gcp"
        # Without GCPs the flight log's camera positions hold what flat ground leaves loose.
        gsrc, gtgt = self.gcp_pts[:2] if gcp else (self.fl_pts or (None, None))
        # Point-to-plane residuals alone shrink with the scale (a cloud collapsed onto one plane
        # fits perfectly): the scale is refined only where GCPs hold it.
        with_scale = bool(conf["refine_scale"]) and gcp and gsrc is not None and len(gsrc) >= 3
        self.lidar_stable_normals = lidar_normals(Ls)
        M, ref = robust_refine(src, Ls, self.lidar_stable_normals, T, gcp_src=gsrc, gcp_tgt=gtgt,
                               dists=conf["refine_dists_m"], sigma_lidar=conf["refine_sigma_lidar_m"],
                               sigma_gcp=conf["refine_sigma_gcp_m" if gcp else "refine_sigma_flightlog_m"],
                               voxel=conf["refine_voxel_m"], scale=with_scale,
                               anchors="GCPs" if gcp else "flight-log positions")  # fmt: skip
        ds = sim3_from_matrix(M)[0] / sim3_from_matrix(T)[0] - 1
        if abs(ds) > conf["refine_max_scale_change"]:
            ref["rejected"] = f"scale changed by {ds:+.2%}; kept the ICP result"
            M = T
        levels.append(ref)
        self.say(f"robust refinement ({ref['kind']}, {ref['refines']}): scale {sim3_from_matrix(M)[0]:.5f}"
                 + (f" - {ref['rejected']}" if "rejected" in ref else ""))
        self.report["icp"] = {"levels": levels, "source_points": int(src_ok.sum()), "target_points": int(stable.sum()),
                              "stable_classes": self.recipe.georef.lidar.classes}  # fmt: skip
        self.tick()
        return M

    def residuals(self, M, xyz, src_ok, L, stable, tree_all) -> None:
        """SfM -> LiDAR distances, the QA warnings, GCP and flight-log residuals."""
        from scipy.spatial import cKDTree

        report = self.report
        d_all, _ = tree_all.query(apply_sim3(M, xyz), k=1, workers=1)
        tree_st = cKDTree(L[stable]) if self.recipe.georef.lidar.classes else tree_all
        d_st, _ = tree_st.query(apply_sim3(M, xyz[src_ok]), k=1, workers=1)
        report["residuals"] = {"sfm_to_lidar_all": _residual_stats(d_all),
                               "sfm_to_lidar_stable": _residual_stats(d_st)}  # fmt: skip
        report["warnings"] = self.warnings()
        for w in report["warnings"]:
            self.say(f"WARNING: {w}")
        if report["init"]["method"] == "gcp" and self.gcp_pts[0] is not None:
            r = apply_sim3(M, self.gcp_pts[0]) - self.gcp_pts[1]
            report["residuals"]["gcp"] = {
                "rmse_m": float(np.sqrt(np.mean(np.sum(r**2, 1)))),
                "per_gcp": {n: [float(v) for v in e] for n, e in zip(self.gcp_pts[2], r, strict=True)},
            }
        if self.fl_pts is not None and self.fl_pts[0] is not None:
            r = apply_sim3(M, self.fl_pts[0]) - self.fl_pts[1]  # camera centres vs the logged GPS positions
            report["residuals"]["flightlog"] = {
                "horizontal_median_m": float(np.median(np.linalg.norm(r[:, :2], axis=1))),
                "vertical_median_m": float(np.median(r[:, 2])), "frames": int(len(r))}  # fmt: skip

    def warnings(self) -> list[str]:
        out, warn = [], self.conf["warn_residual_m"]
        med = self.report["residuals"]["sfm_to_lidar_stable"].get("median_m")
        if med is not None and med > warn:
            out.append(f"SfM->LiDAR median distance {med:.2f} m > {warn} m: "
                       "the SfM model may be bent or wrongly merged")  # fmt: skip
        if self.icp_scale_change is not None:
            out.append(f"scaled ICP wanted to change the scale by {self.icp_scale_change:+.1%} (kept the start's)")
        init = self.report["init"]
        if init.get("method") == "gcp" and init.get("outliers") and len(init["outliers"]) >= init.get("inliers", 0):
            out.append(f"{len(init['outliers'])} of {len(init['outliers']) + init.get('inliers', 0)} GCPs "
                       "disagree with the similarity (outliers)")  # fmt: skip
        return out

    def agl(self, M, L, C) -> dict:
        """Each registered camera's height over the LiDAR ground (class 2) below it."""
        from scipy.spatial import cKDTree

        rec = self.rec
        ground = L[C == 2] if np.any(C == 2) else L
        gtree = cKDTree(ground[:, :2])
        agl = {}
        for iid in sorted(rec.reg_image_ids()):
            c = apply_sim3(M, rec.images[iid].projection_center()[None])[0]
            nb = gtree.query_ball_point(c[:2], self.conf["agl_radius_m"])
            agl[rec.images[iid].name] = float(c[2] - np.median(ground[nb, 2])) if nb else None
        return agl

    def check_geometry(self, ids) -> None:
        """Per-sequence residuals of the world-frame model; sequences out of bounds split off
        and re-aligned on their own; the GCP bundle adjustment; the final figures and the
        gate's verdict (``report["qa"]``; the runner refuses to publish a failed one)."""
        g, q = self.recipe.georef, self._qa_inputs(ids)
        limits = georeg_qa.qa_limits(g.qa)
        first, _ = georeg_qa.residuals(self.rec, q)
        actions = {}
        for seq, bad in georeg_qa.gate(first, limits).items():
            if bad and len(first) > 1:
                actions[seq] = {"before": first[seq], "failed": bad,
                                **georeg_qa.split_and_realign(self.rec, seq, q, self.conf)}  # fmt: skip
                self.say(f"{seq}: {'; '.join(bad)} -> {actions[seq]['action']}")
        ba = gcp_bundle_adjustment(self.rec, q.gcps, min_gcps=int(limits["min_gcps"]),
                                   loss_scale_px=self.conf["ba_loss_scale_px"])  # fmt: skip
        if ba["ran"]:
            self.say(f"GCP bundle adjustment: {ba['gcps']} GCPs, cameras moved {ba['camera_shift_median_m']:.3f} m (median)")
        gauge = {"ran": False, "why": f"gauge: {self.conf['gauge']}"}
        if ba["ran"] and self.conf["gauge"] == "joint":
            gauge = joint_gauge(self.rec, q, self.conf, min_gcps=int(limits["min_gcps"]))
            if gauge["ran"]:
                self.say(f"gauge from the GCPs and the LiDAR: cameras moved {gauge['camera_shift_median_m']:.3f} m "
                         f"(median), GCP chi-square +{gauge['gcp_chi2_rise']:.1f}"
                         + ("" if gauge["accepted"] else f" > {gauge['gcp_chi2_limit']:.1f}: kept the GCPs' own"))
        per_seq, frames = georeg_qa.residuals(self.rec, q)
        for seq, r in georeg_qa.registration(self.rec, q).items():
            per_seq.setdefault(seq, {"frames": 0}).update(r)
        failures = {k: v for k, v in georeg_qa.gate(per_seq, limits).items() if v}
        self.report["qa"] = {"thresholds": limits, "sequences": per_seq, "repairs": actions, "bundle_adjustment": ba,
                             "gauge": gauge,
                             "passed": not failures, "failures": failures}  # fmt: skip
        self.report["frame_quality"] = georeg_qa.frame_quality(frames)
        self.report["agl_m"] = self.agl_world()
        for seq, bad in failures.items():
            self.say(f"QA FAILED {seq}: {'; '.join(bad)}")

    def _qa_inputs(self, ids) -> georeg_qa.QaInputs:
        from scipy.spatial import cKDTree

        from .georeg_init import flightlog_positions, gcp_observations

        g, rec = self.recipe.georef, self.rec
        seq_of = {str(Path(f["image"]).relative_to("images")): f["sequence"] for f in self.frames_info["frames"]}
        gcps = {}
        if g.gcp is not None:
            obs, _ = gcp_observations(read_gcp_file(self.recipe.resolve(g.gcp.file)), rec, self.frames_info,
                                      self.sfm_info)  # fmt: skip
            off = np.array([0.0, 0.0, g.gcp.height_offset_m or 0.0])
            gcps = {n: [(uv, im.image_id, v[0][3]["geo"] - self.shift + off) for uv, im, _, _ in v]
                    for n, v in obs.items()}  # fmt: skip
        fl = {}
        if g.flightlog is not None:
            fl = flightlog_positions(self.recipe, self.frames_info, self.shift,
                                     names={rec.images[i].name for i in rec.reg_image_ids()})  # fmt: skip
        strong = georeg_qa.well_triangulated(rec, ids, float(self.conf["qa_min_tri_angle_deg"]))
        return georeg_qa.QaInputs(self.lidar_stable, self.lidar_stable_normals, cKDTree(self.lidar_stable),
                                  gcps, fl, np.asarray(ids), seq_of, strong)  # fmt: skip

    def agl_world(self) -> dict:
        """AGL of the final (world-frame) cameras over the LiDAR ground."""
        return self.agl(np.eye(4), self._L, self._C)


def _write(out: Path, rec, M, inlier_ids, report) -> None:
    """The model (already in world coordinates), inliers.npy and georeg.json (last)."""
    s, R, t = sim3_from_matrix(M)
    report["sim3"] = {"scale": s, "rotation": R.tolist(), "translation": t.tolist(), "matrix": M.tolist(),
                      "maps": "SfM model -> world (CRS minus global_shift)"}  # fmt: skip
    (out / "model").mkdir(exist_ok=True)
    rec.write_binary(str(out / "model"))
    buf = io.BytesIO()
    np.save(buf, inlier_ids)
    atomic_write_bytes(out / "inliers.npy", buf.getvalue())
    atomic_write_json(out / "georeg.json", report)
