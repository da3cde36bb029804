"""Geometry checks of the georeg stage: residuals per sequence and per frame against the LiDAR,
the GCPs and the flight log, the repair of a sequence that is out of bounds, and the gate.

Residuals (world frame, after the alignment):

* ``lidar_offset_m`` (per frame; ``georeg_residual_m`` in ``frames.csv``): the median *signed*
  point-to-plane distance of the SfM points the frame sees to the LiDAR of the stable classes
  (nearest point, its PCA normal, + above). A per-frame bias: the SfM points' own noise
  (0.3 m absolute median on a 12-frame forward pass whose cameras are 0.09 m from the truth)
  averages out, a bent or wrongly merged part of the model does not. The absolute median is
  reported (``lidar_abs_median_m``) but not gated. Point-to-point distances would mostly
  measure the LiDAR's spacing (0.33 m median at 4 pts/m2 on a good fit).
* ``gcp_rmse_m``: the reprojection errors of the surveyed GCPs in the sequence's frames, put
  on the ground (pixels x depth / focal length), RMS over the observations; per frame the
  median in pixels (``gcp_reproj_px``). Triangulating each GCP from one forward pass instead
  was 0.2-0.3 m off along the track on cameras within 0.1 m of the truth.
* ``flightlog_dxy_m`` / ``flightlog_dz_m``: camera centre minus logged position, horizontally,
  and vertically after removing the sequence's median (GPS altitude carries a constant bias
  that the LiDAR measures better); the sequence figure is the largest frame's.

* ``camera_sigma_m`` (per frame): how well the GCPs pin the camera centre, as a 1-sigma 3D
  figure: the similarity (rotation, translation, scale) by which the whole model could still
  move with the GCPs' observations as the only hold, its covariance from those observations
  (pixel noise = their RMS residual), carried to the camera centre. A camera 80 m from the
  ground sees a small rotation about the GCPs' centroid as a shift of decimetres. Reported,
  and gated only where ``georef.qa.camera_sigma_m`` is set. On 40 synthetic scenes the median
  camera error was 0.89x this figure (a 3D Gaussian's median: 0.89 sigma), so it is what the
  remaining camera error is made of.

A sequence out of bounds is **split off**: its observations of points that other sequences
also see are removed (those ties are what merged it wrongly), and it is aligned on its own:
a similarity from its own GCPs (or flight-log positions), then rigid robust refinement to the
LiDAR. The gate (:func:`gate`) compares the final figures with the thresholds of
``georef.qa`` (defaults :data:`QA_DEFAULTS`, stated in docs/conventions.md).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from .icp import apply_sim3, robust_refine, sim3_from_matrix, sim3_to_matrix

__all__ = ["QA_DEFAULTS", "QaInputs", "qa_limits", "residuals", "registration", "gate", "split_and_realign",
           "frame_quality", "camera_sigma", "gcp_views", "gcp_jacobian", "well_triangulated"]

# Bounds of a publishable geometry (recipe: georef.qa). The flight-log bound is loose on
# purpose: GPS is metres off frame to frame (white noise plus a wandering bias), while a
# wrongly merged sequence is off by tens of metres.
QA_DEFAULTS = {"lidar_offset_m": 0.3, "gcp_rmse_m": 0.2, "gcp_frame_px": 2.5, "flightlog_max_m": 5.0,
               "min_gcps": 3, "camera_sigma_m": None,  # None: reported, not gated
               "min_registered_fraction": 0.5}


@dataclass
class QaInputs:
    """What the checks compare with: stable LiDAR (points, normals, KD-tree), the GCP
    observations ``{name: [(uv, image_id, surveyed xyz)]}``, the flight-log position of each
    image name, the SfM point ids that qualify, and the sequence of each image name."""

    lidar: np.ndarray
    normals: np.ndarray
    tree: object
    gcps: dict = field(default_factory=dict)
    flightlog: dict = field(default_factory=dict)
    point_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    sequence_of: dict = field(default_factory=dict)
    strong: np.ndarray | None = None  # per point id: seen under a wide triangulation angle


def well_triangulated(rec, point_ids, min_angle_deg: float) -> np.ndarray:
    """Per id of ``point_ids``: whether the point is seen under a triangulation angle (the
    widest between two of its rays) of at least ``min_angle_deg``. The per-frame LiDAR offset
    is measured on these points where a frame has ``MIN_POINTS`` of them. Why: with the *true*
    cameras, the tracks of hilly-mixed passes seen under 2-4 deg triangulated 0.3-0.6 m short
    (under 2 deg 1.7 m, 4-8 deg up to 0.27 m, 8 deg and more within 0.07 m; README, the geometry
    gate): narrow angles measure the triangulation, not the cameras."""
    ids = np.asarray(point_ids, dtype=np.int64)
    ok = np.ones(len(ids), bool)
    if min_angle_deg <= 0 or len(ids) == 0:
        return ok
    centre = {int(i): rec.images[i].projection_center() for i in rec.reg_image_ids()}
    cos_lim = np.cos(np.radians(min_angle_deg))
    for k, pid in enumerate(ids):
        if not rec.exists_point3D(int(pid)):
            continue
        p = rec.points3D[int(pid)]
        r = p.xyz - np.array([centre[int(el.image_id)] for el in p.track.elements])
        r /= np.linalg.norm(r, axis=1, keepdims=True)
        ok[k] = np.min(np.einsum("ik,jk->ij", r, r)) <= cos_lim
    return ok


def _point_to_plane(q: QaInputs, xyz: np.ndarray) -> np.ndarray:
    """Signed point-to-plane distances to the stable LiDAR (normals turned up: + is above)."""
    if len(xyz) == 0:
        return np.zeros(0)
    _, nn = q.tree.query(xyz, k=1, workers=1)
    n = q.normals[nn] * np.where(q.normals[nn][:, 2] < 0, -1.0, 1.0)[:, None]
    return np.einsum("ij,ij->i", xyz - q.lidar[nn], n)


def _triangulate(views) -> np.ndarray | None:
    """A GCP from its (uv, image) observations (the initial alignment's triangulation)."""
    from .georeg_init import triangulate_gcp

    if len(views) < 2:
        return None
    res = triangulate_gcp(np.array([uv for uv, _ in views]), [im for _, im in views])
    return None if res is None else np.asarray(res["xyz"]).ravel()


def _gcp_ground_errors(rec, q: QaInputs) -> dict[str, list[tuple[str, float, float]]]:
    """Per image name: (GCP, reprojection error px, the same on the ground in metres: px times
    depth over focal length) of each surveyed GCP it observes."""
    out: dict[str, list] = {}
    for name, views in sorted(q.gcps.items()):
        for uv, iid, X in views:
            im = rec.images[iid]
            xy = im.project_point(X)
            if xy is None:
                continue
            px = float(np.linalg.norm(xy - uv))
            z = float((im.cam_from_world() * X)[2])
            out.setdefault(im.name, []).append((name, px, px * z / float(rec.cameras[im.camera_id].mean_focal_length())))
    return out


def residuals(rec, q: QaInputs) -> tuple[dict, dict]:
    """(per sequence, per frame) residuals of the world-frame model ``rec``."""
    images = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    ok = [rec.exists_point3D(int(p)) for p in q.point_ids]
    pids = [int(p) for p, o in zip(q.point_ids, ok, strict=True) if o]
    strong = (np.asarray(q.strong)[np.asarray(ok, bool)] if q.strong is not None and len(ok)
              else np.ones(len(pids), bool))  # fmt: skip
    d = _point_to_plane(q, np.array([rec.points3D[p].xyz for p in pids]).reshape(-1, 3))
    seen: dict[int, list[int]] = {}
    for k, p in enumerate(pids):
        for el in rec.points3D[p].track.elements:
            seen.setdefault(int(el.image_id), []).append(k)
    gcp = _gcp_ground_errors(rec, q)
    sigma = camera_sigma(rec, q)
    frames: dict[str, dict] = {}
    for name, im in sorted(images.items()):
        idx = sorted(set(seen.get(im.image_id, [])))
        wide = [k for k in idx if strong[k]]
        idx = wide if len(wide) >= MIN_POINTS else idx  # too few: all of its points, as before
        px = [e[1] for e in gcp.get(name, [])]
        frames[name] = {"lidar_offset_m": float(np.median(d[idx])) if len(idx) >= MIN_POINTS else None,
                        "points": len(idx), "gcp_reproj_px": float(np.median(px)) if px else None,
                        "camera_sigma_m": sigma.get(name)}  # fmt: skip
    per_seq: dict[str, dict] = {}
    for seq in sorted(set(q.sequence_of[n] for n in images)):
        names = [n for n in images if q.sequence_of[n] == seq]
        per_seq[seq] = _sequence_figures(q, names, frames, d, seen, images, gcp)
    return per_seq, frames


MIN_POINTS = 30  # SfM points a frame needs for its LiDAR offset


def gcp_views(q: QaInputs) -> list[tuple]:
    """The (uv, image id, surveyed xyz) observations of the GCPs seen in two or more frames."""
    return [(uv, iid, np.asarray(X, dtype=np.float64)) for _, v in sorted(q.gcps.items())
            if len({iid for _, iid, _ in v}) >= 2 for uv, iid, X in v]  # fmt: skip


def gcp_jacobian(rec, views, c: np.ndarray, S: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(J, r) of the GCP observations ``views`` when the whole model moves as one body: r the
    reprojection residuals (projected - observed, px, stacked u, v) of the model moved by the
    similarity ``S`` (4x4, default none), J their derivative in a further similarity of 7
    parameters (rotation vector, translation, log scale; about ``c``) composed after it.
    Views behind a camera are left out. First order, written out: pycolmap's
    ``estimate_ba_covariance`` does not see constant points."""
    s, Rs, ts = sim3_from_matrix(S) if S is not None else (1.0, np.eye(3), np.zeros(3))
    rows, res = [], []
    for uv, iid, X in views:
        im = rec.images[iid]
        T = im.cam_from_world()
        # Moving the model by S moves its cameras: world -> camera is p ~ R Rs^T (X - ts) + s t.
        R = T.rotation.matrix() @ Rs.T
        p = R @ X + s * np.asarray(T.translation) - R @ ts
        if p[2] <= 0:
            continue
        cam = rec.cameras[im.camera_id]  # PINHOLE: the model is undistorted
        fx, fy = float(cam.focal_length_x), float(cam.focal_length_y)
        cx, cy = float(cam.principal_point_x), float(cam.principal_point_y)
        duv_dp = np.array([[fx / p[2], 0.0, -fx * p[0] / p[2] ** 2], [0.0, fy / p[2], -fy * p[1] / p[2] ** 2]])
        # Moving the model by U is moving the fixed GCP by U^-1: dX = -(w x (X-c) + t + l (X-c)).
        dX = np.hstack([_skew(X - c), -np.eye(3), -(X - c)[:, None]])
        rows.append(duv_dp @ R @ dX)
        res.append(np.array([fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy]) - np.asarray(uv))
    if not rows:
        return np.zeros((0, 7)), np.zeros(0)
    return np.concatenate(rows), np.concatenate(res)


def camera_sigma(rec, q: QaInputs, min_gcps: int = 3) -> dict[str, float]:
    """Per image name: the 1-sigma 3D uncertainty (m) of the camera centre that the GCP
    observations leave, the model moving as one body (module docstring); empty with fewer
    than ``min_gcps`` GCPs seen twice. First order in the similarity's 7 parameters
    (:func:`gcp_jacobian`, about the GCPs' centroid), pixel noise their RMS residual."""
    views = gcp_views(q)
    if len({tuple(X) for _, _, X in views}) < min_gcps:
        return {}
    c = np.mean([X for _, _, X in views], axis=0)
    J, r = gcp_jacobian(rec, views, c)
    if len(r) < 8:
        return {}
    dof = max(len(r) - 7, 1)
    # einsum, not BLAS: the figure goes into frames.csv, and a BLAS sum split over another
    # number of threads would change its last bits (and the MANIFEST) between processes.
    N = np.einsum("ki,kj->ij", J, J)
    if np.linalg.cond(N) > 1e12:
        return {}
    cov = (np.einsum("i,i->", r, r) / dof) * np.linalg.inv(N)
    out = {}
    for iid in sorted(rec.reg_image_ids()):
        C = rec.images[iid].projection_center()
        JC = np.hstack([-_skew(C - c), np.eye(3), (C - c)[:, None]])
        out[rec.images[iid].name] = float(np.sqrt(max(np.einsum("ij,jk,ik->", JC, cov, JC), 0.0)))
    return out


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _sequence_figures(q, names, frames, d, seen, images, gcp) -> dict:
    idx = sorted({k for n in names for k in seen.get(images[n].image_id, [])})
    off = [abs(frames[n]["lidar_offset_m"]) for n in names if frames[n]["lidar_offset_m"] is not None]
    g = [e for n in names for e in gcp.get(n, [])]
    out = {"frames": len(names), "points": len(idx),
           "lidar_abs_median_m": float(np.median(np.abs(d[idx]))) if idx else None,
           "lidar_offset_max_m": float(np.max(off)) if off else None,
           "lidar_offset_median_m": float(np.median(off)) if off else None,
           "gcps": len({e[0] for e in g}), "gcp_observations": len(g),
           "gcp_rmse_m": float(np.sqrt(np.mean([e[2] ** 2 for e in g]))) if g else None,
           "gcp_rmse_px": float(np.sqrt(np.mean([e[1] ** 2 for e in g]))) if g else None}  # fmt: skip
    px = [(frames[n]["gcp_reproj_px"], n) for n in names if frames[n]["gcp_reproj_px"] is not None]
    if px:
        out["gcp_frame_px_max"], out["gcp_frame_px_worst"] = max(px)
    sig = [frames[n]["camera_sigma_m"] for n in names if frames[n].get("camera_sigma_m") is not None]
    if sig:
        out["camera_sigma_median_m"], out["camera_sigma_max_m"] = float(np.median(sig)), float(np.max(sig))
    fl = [n for n in names if n in q.flightlog]
    if fl:
        r = np.array([images[n].projection_center() - q.flightlog[n] for n in fl])
        dz = r[:, 2] - np.median(r[:, 2])
        for n, dxy, z in zip(fl, np.linalg.norm(r[:, :2], axis=1), dz, strict=True):
            frames[n]["flightlog_dxy_m"], frames[n]["flightlog_dz_m"] = float(dxy), float(z)
        out["flightlog_max_dxy_m"] = float(np.max(np.linalg.norm(r[:, :2], axis=1)))
        out["flightlog_max_dz_m"] = float(np.max(np.abs(dz)))
        out["flightlog_vertical_bias_m"] = float(np.median(r[:, 2]))
    return out


def qa_limits(spec) -> dict:
    """The gate's bounds: the recipe's ``georef.qa`` (a GeoQaSpec or a dict) over the defaults."""
    given = dataclasses.asdict(spec) if dataclasses.is_dataclass(spec) else dict(spec or {})
    return {**QA_DEFAULTS, **{k: v for k, v in given.items() if v is not None}}


def registration(rec, q: QaInputs) -> dict[str, dict]:
    """Registered and sampled frames of every sequence of the scene, a sequence SfM lost
    entirely included (the residuals only see the registered ones)."""
    reg = {rec.images[i].name for i in rec.reg_image_ids()}
    out: dict[str, dict] = {}
    for name, seq in sorted(q.sequence_of.items()):
        r = out.setdefault(seq, {"frames_registered": 0, "frames_total": 0})
        r["frames_total"] += 1
        r["frames_registered"] += name in reg
    return out


def gate(per_seq: dict, thresholds) -> dict[str, list[str]]:
    """The failed bounds of each sequence (empty: publishable); ``thresholds`` as
    :func:`qa_limits` takes them. Registration is checked where ``per_seq`` has
    :func:`registration`'s figures."""
    t = qa_limits(thresholds)
    out = {}
    for seq, s in per_seq.items():
        bad = []
        if s.get("frames_total") and s["frames_registered"] < t["min_registered_fraction"] * s["frames_total"]:
            bad.append(f"{s['frames_registered']} of {s['frames_total']} frames registered "
                       f"(< {100 * t['min_registered_fraction']:.0f} %)")  # fmt: skip
        if not s.get("frames"):  # nothing registered: no residuals to check
            out[seq] = bad
            continue
        if s.get("lidar_offset_max_m") is None or s["lidar_offset_max_m"] > t["lidar_offset_m"]:
            bad.append(f"SfM->LiDAR offset up to {_fmt(s.get('lidar_offset_max_m'))} m > {t['lidar_offset_m']} m")
        if s.get("gcp_rmse_m") is not None and s["gcps"] >= t["min_gcps"] and s["gcp_rmse_m"] > t["gcp_rmse_m"]:
            bad.append(f"GCP RMSE {s['gcp_rmse_m']:.3f} m > {t['gcp_rmse_m']} m ({s['gcps']} GCPs)")
        if s.get("gcp_frame_px_max") is not None and s["gcp_frame_px_max"] > t["gcp_frame_px"]:
            bad.append(f"{s['gcp_frame_px_worst']}: GCP reprojection {s['gcp_frame_px_max']:.2f} px > {t['gcp_frame_px']} px")
        if t.get("camera_sigma_m") is not None and s.get("camera_sigma_max_m", 0.0) > t["camera_sigma_m"]:
            bad.append(f"GCP-limited camera sigma up to {s['camera_sigma_max_m']:.3f} m > {t['camera_sigma_m']} m")
        for k in ("flightlog_max_dxy_m", "flightlog_max_dz_m"):
            if s.get(k) is not None and s[k] > t["flightlog_max_m"]:
                what = "horizontal" if "dxy" in k else "vertical (bias removed)"
                bad.append(f"flight-log {what} residual up to {s[k]:.2f} m > {t['flightlog_max_m']} m")
        out[seq] = bad
    return out


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def frame_quality(frames: dict) -> dict[str, dict]:
    """The ``frames.csv`` quality columns of each image name (None: not measured)."""
    keys = ("georeg_residual_m", "gcp_reproj_px", "flightlog_dxy_m", "flightlog_dz_m", "camera_sigma_m")
    src = ("lidar_offset_m", "gcp_reproj_px", "flightlog_dxy_m", "flightlog_dz_m", "camera_sigma_m")
    return {n: {k: f.get(s) for k, s in zip(keys, src, strict=True)} for n, f in frames.items()}


# -- repair ----------------------------------------------------------------------------------
def split_and_realign(rec, seq: str, q: QaInputs, conf: dict) -> dict:
    """Split sequence ``seq`` off the model (drop its observations of points other sequences
    see) and align it on its own; edits ``rec`` in place. Returns what was done."""
    import pycolmap

    mine = {i for i in rec.reg_image_ids() if q.sequence_of[rec.images[i].name] == seq}
    dropped = 0
    for pid in list(rec.point3D_ids()):
        els = [(int(e.image_id), int(e.point2D_idx)) for e in rec.points3D[pid].track.elements]
        ours = [e for e in els if e[0] in mine]
        if ours and len(ours) < len(els):
            for iid, p2 in ours:
                rec.delete_observation(iid, p2)  # a track left with < 2 views goes with it
                dropped += 1
    own_pts = [p for p in rec.point3D_ids() if all(int(e.image_id) in mine for e in rec.points3D[p].track.elements)]
    src, tgt, anchors = _anchors(rec, seq, q, mine)
    if len(src) < 3:
        return {"action": "split", "aligned": False, "dropped_observations": dropped,
                "why": f"only {len(src)} GCPs / flight-log positions of its own"}  # fmt: skip
    ro = pycolmap.RANSACOptions()
    ro.max_error = float(conf["gcp_ransac_m"] if anchors == "GCPs" else conf["flightlog_ransac_m"])
    ro.random_seed = 0
    sim = pycolmap.estimate_sim3d_robust(src, tgt, ro)
    if sim is None or "tgt_from_src" not in sim:
        return {"action": "split", "aligned": False, "dropped_observations": dropped, "why": "no similarity"}
    C = sim3_to_matrix(sim["tgt_from_src"])
    xyz = np.array([rec.points3D[p].xyz for p in own_pts]).reshape(-1, 3)
    if len(xyz) >= 50:
        C, ref = robust_refine(xyz, q.lidar, q.normals, C, gcp_src=src, gcp_tgt=tgt, tree=q.tree,
                               dists=conf["refine_dists_m"], sigma_lidar=conf["refine_sigma_lidar_m"],
                               sigma_gcp=conf["refine_sigma_gcp_m" if anchors == "GCPs" else "refine_sigma_flightlog_m"],
                               voxel=conf["refine_voxel_m"], scale=False, anchors=anchors)  # fmt: skip
    before = np.array([rec.images[i].projection_center() for i in sorted(mine)])
    apply_to_images(rec, mine, own_pts, C)
    moved = np.linalg.norm(np.array([rec.images[i].projection_center() for i in sorted(mine)]) - before, axis=1)
    return {"action": "split and re-aligned", "aligned": True, "anchors": anchors, "anchor_points": int(len(src)),
            "dropped_observations": dropped, "correction_scale": sim3_from_matrix(C)[0],
            "cameras_moved_median_m": float(np.median(moved))}  # fmt: skip


def _anchors(rec, seq, q, mine) -> tuple[np.ndarray, np.ndarray, str]:
    """(model points, world points, kind): the sequence's own triangulated GCPs, else its
    camera centres and flight-log positions."""
    src, tgt = [], []
    for _, views in sorted(q.gcps.items()):
        X = _triangulate([(uv, rec.images[iid]) for uv, iid, _ in views if iid in mine])
        if X is not None:
            src.append(X)
            tgt.append(views[0][2])
    if len(src) >= 3:
        return np.array(src), np.array(tgt), "GCPs"
    ims = [rec.images[i] for i in sorted(mine) if rec.images[i].name in q.flightlog]
    src = np.array([im.projection_center() for im in ims]).reshape(-1, 3)
    return src, np.array([q.flightlog[im.name] for im in ims]).reshape(-1, 3), "flight-log positions"


def apply_to_images(rec, image_ids, point_ids, C: np.ndarray) -> None:
    """Apply the world similarity ``C`` to some images and points of ``rec`` (a part of the
    model moved on its own): X' = C X, so cam_from_world' = s * cam_from_world o C^-1."""
    import pycolmap

    s, Rc, tc = sim3_from_matrix(C)
    for iid in image_ids:
        im = rec.images[iid]
        T = im.cam_from_world()
        R = T.rotation.matrix()
        Rn = R @ Rc.T
        tn = s * np.asarray(T.translation) - Rn @ tc
        rec.frames[im.frame_id].set_cam_from_world(im.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(Rn), tn))
    for p in point_ids:
        rec.points3D[p].xyz = apply_sim3(C, np.asarray(rec.points3D[p].xyz)[None])[0]
