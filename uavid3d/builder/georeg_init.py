"""The georeg stage's initial similarity (SfM model -> world): from GCPs (triangulated in the
model, then ``pycolmap.estimate_sim3d_robust``) or from the flight log (camera centres -> GPS
positions; on a straight flight line the roll about the line comes from the ground plane)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geo.crs import parse_crs, transformer
from ..geo.flightlog import read_flight_log
from ..geo.gcp import GcpFile
from .icp import sim3_matrix, sim3_to_matrix

__all__ = ["gcp_init", "gcp_observations", "triangulate_gcp", "flightlog_positions", "flightlog_init", "flightlog_similarity",
           "align_line"]

# The flight-log Sim3 is kept only where it pins the roll about the flight line to ~3 deg (GPS
# noise over the cameras' cross-track spread); elsewhere the ground plane gives the roll.
MAX_ROLL_STD_RAD = 0.05


def _match_image(name: str, frames: list[dict]) -> list[dict]:
    """Frames whose source file is the GCP row's image (full relative path, or a suffix)."""
    name = name.replace("\\", "/").lstrip("./")
    hits = [f for f in frames if f["source"] == name or f["source"].endswith("/" + name)]
    if not hits and "/" in name:
        # "seq/000012.png" style: sequence name + file name
        seq, base = name.split("/", 1)[0], name.rsplit("/", 1)[-1]
        hits = [f for f in frames if f["sequence"] == seq and f["source"].rsplit("/", 1)[-1] == base]
    return hits


def gcp_observations(gcps: GcpFile, rec, frames_info, sfm_info) -> tuple[dict[str, list], dict]:
    """Each GCP's observations in the registered frames: ``{name: [(uv, image, camera, row)]}``
    with ``uv`` in output (model) pixels, and the counts of rows that matched no sampled frame
    or an unregistered one."""
    from ..camera import from_pycolmap
    from .frames import camera_from_json, source_to_output_pixels

    frames = frames_info["frames"]
    by_image = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    obs: dict[str, list] = {}
    report = {"rows": len(gcps.rows), "unmatched_rows": 0, "unregistered_rows": 0}
    for r in gcps.rows:
        hits = _match_image(r["image"], frames)
        if len(hits) > 1:
            raise InputError(f"{gcps.path}: line {r['line']}: image {r['image']!r} matches frames of "
                             f"several sequences ({', '.join(h['frame_id'] for h in hits)}); "
                             "write the image name with its folder")  # fmt: skip
        if not hits:
            report["unmatched_rows"] += 1  # the image is not a sampled frame
            continue
        f = hits[0]
        iname = str(Path(f["image"]).relative_to("images"))
        im = by_image.get(iname)
        if im is None:
            report["unregistered_rows"] += 1
            continue
        cam = rec.cameras[im.camera_id]
        dist = None
        if sfm_info.get("distorted_cameras"):
            dist = camera_from_json(sfm_info["distorted_cameras"][str(sfm_info["image_camera"][iname])])
        uv = source_to_output_pixels(frames_info["sequences"][f["sequence"]], r["uv"], dist, from_pycolmap(cam))[0]
        obs.setdefault(r["name"], []).append((uv, im, cam, r))
    return obs, report


def triangulate_gcp(uv, images) -> dict | None:
    """A GCP from its pixel observations ``uv`` (N, 2) in registered ``images``: pycolmap's
    robust triangulation (``xyz``, ``inliers``), or None."""
    import pycolmap

    topt = pycolmap.EstimateTriangulationOptions()
    topt.ransac.max_error = np.radians(0.5)  # angular, ~4 px at 512x1024
    topt.ransac.random_seed = 0
    return pycolmap.estimate_triangulation(np.asarray(uv), [im.cam_from_world() for im in images],
                                           [im.camera for im in images], topt)  # fmt: skip


def gcp_init(gcps: GcpFile, spec, conf, rec, frames_info, sfm_info, shift, height_offset):
    import pycolmap

    obs, report = gcp_observations(gcps, rec, frames_info, sfm_info)
    names, src, tgt, per = [], [], [], []
    for name in sorted(obs):
        o = obs[name]
        if len(o) < 2:
            per.append({"name": name, "views": len(o), "used": False, "why": "seen in fewer than 2 registered frames"})
            continue
        res = triangulate_gcp(np.array([x[0] for x in o]), [x[1] for x in o])
        if res is None:
            per.append({"name": name, "views": len(o), "used": False, "why": "triangulation failed"})
            continue
        geo = o[0][3]["geo"] - shift + [0, 0, height_offset]
        names.append(name)
        src.append(np.asarray(res["xyz"]).ravel())
        tgt.append(geo)
        per.append({"name": name, "views": len(o), "inlier_views": int(np.sum(res["inliers"])), "used": True})
    report["gcps"] = per
    if len(src) < 3:
        return None, {**report, "error": f"only {len(src)} GCPs could be triangulated (3 needed)"}
    src, tgt = np.array(src), np.array(tgt)
    sim = None
    # A rough model (small frames, short baselines) triangulates GCPs metres off: widen the
    # RANSAC threshold step by step rather than give up.
    for thr in (1.0, 3.0, 10.0):
        ro = pycolmap.RANSACOptions()
        ro.max_error = float(conf["gcp_ransac_m"]) * thr
        ro.random_seed = 0
        sim = pycolmap.estimate_sim3d_robust(src, tgt, ro)
        if sim is not None and "tgt_from_src" in sim:
            report["ransac_threshold_m"] = ro.max_error
            break
    if sim is None or "tgt_from_src" not in sim:
        return None, {**report, "error": "estimate_sim3d_robust found no similarity (collinear GCPs?)"}
    M = sim3_to_matrix(sim["tgt_from_src"])
    inl = np.asarray(sim["inlier_mask"], dtype=bool)
    report["inliers"] = int(inl.sum())
    report["outliers"] = [n for n, ok in zip(names, inl, strict=True) if not ok]
    # Only the RANSAC inliers go on to the refinement.
    report["_src"], report["_tgt"], report["_names"] = src[inl], tgt[inl], [n for n, ok in zip(names, inl, strict=True) if ok]
    return M, report


def flightlog_positions(recipe, frames_info, shift, names=None) -> dict[str, np.ndarray]:
    """The flight log's position (scene CRS minus ``shift``) of each frame, by image name (only
    those in ``names`` when given, e.g. a model's registered images): rows naming the frame's
    file, else interpolated at the frame's index or time."""
    fl = recipe.georef.flightlog
    tf = None
    out: dict[str, np.ndarray] = {}
    frames_by_seq: dict[str, list[dict]] = {}
    for f in frames_info["frames"]:
        frames_by_seq.setdefault(f["sequence"], []).append(f)
    for seq in recipe.sequences:
        path = recipe.resolve(fl.files.format(sequence=seq.name))
        log = read_flight_log(path, complete=True)
        crs = parse_crs(fl.crs, f"{recipe.name}: georef.flightlog.crs")
        if tf is None:
            tf = transformer(crs, recipe.location.crs)
        if bool(log["geographic"]):
            E, N = tf.transform(log["lon"], log["lat"])
            Z = log["alt"]
        else:
            E, N = tf.transform(log["x"], log["y"])
            Z = log["z"]
        Z = Z + (fl.height_offset_m or 0.0)
        pos = np.c_[E, N, Z] - shift
        by_file = {}
        if "image" in log:  # rows naming the frame's file: no clock needed
            by_file = {Path(n).name: pos[i] for i, n in enumerate(log["image"]) if n}
        key = None
        if "frame" in log or "time" in log:
            key, order = ((log["frame"], np.argsort(log["frame"])) if "frame" in log
                          else (log["time"] - fl.time_offset_s, np.argsort(log["time"])))  # fmt: skip
            key, kpos = key[order], pos[order]
        for f in frames_by_seq.get(seq.name, []):
            iname = str(Path(f["image"]).relative_to("images"))
            if names is not None and iname not in names:
                continue
            g = by_file.get(Path(f["source"].split("#")[0]).name) if "#" not in f["source"] else None
            if g is None and key is not None:
                k = f["index"] if "frame" in log else f["time_s"]
                if k is None or k < key[0] or k > key[-1]:
                    continue
                g = np.array([np.interp(k, key, kpos[:, j]) for j in range(3)])
            if g is not None:
                out[iname] = g
    return out


def flightlog_init(recipe, conf, rec, frames_info, shift):
    """Camera centres -> GPS positions, robust to a straight flight line."""
    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    pos = flightlog_positions(recipe, frames_info, shift, names=by_name)
    src = [by_name[n].projection_center() for n in pos]
    tgt = list(pos.values())
    if len(src) < 3:
        return None, {"error": f"only {len(src)} registered frames have a flight-log position"}
    src, tgt = np.array(src), np.array(tgt)
    views = np.array([by_name[n].cam_from_world().rotation.matrix()[2] for n in pos])  # optical axes
    pts = np.array([p.xyz for p in rec.points3D.values()])
    M, report = flightlog_similarity(src, tgt, views, pts, float(conf["flightlog_ransac_m"]))
    return M, {"frames": len(src), **report, "_src": src, "_tgt": tgt}


def flightlog_similarity(src, tgt, views, ground, ransac_m: float) -> tuple[np.ndarray, dict]:
    """Similarity (4x4) from camera centres ``src`` (N, 3, model) to flight-log positions
    ``tgt`` (N, 3, world, z up): the positions' robust Sim3 where it fixes the roll about the
    flight line, else :func:`align_line` (``views``: (N, 3) optical axes, model frame).

    Only the cameras' cross-track spread measures that roll: with GPS noise sigma (from the
    Sim3's residuals) and the cross-track singular value ``s * sv[1]`` (metres), its standard
    error is about ``sigma / (s * sv[1])``. A near-straight line wiggling sideways by about the
    GPS noise leaves it to chance (8 frames of the tiny world came out upside down, cameras
    looking up, 84 m above the LiDAR); the Sim3 must also leave the cameras looking down."""
    import pycolmap

    sv = np.linalg.svd(src - src.mean(0), compute_uv=False)
    report: dict = {"degenerate_line": bool(sv[1] < 0.05 * sv[0])}
    if not report["degenerate_line"]:
        ro = pycolmap.RANSACOptions()
        ro.max_error = ransac_m
        ro.random_seed = 0
        sim = pycolmap.estimate_sim3d_robust(src, tgt, ro)
        if sim is None or "tgt_from_src" not in sim:
            report["note"] = "robust Sim3 failed; used the line + ground-plane construction"
            return align_line(src, tgt, ground, views), report
        M = sim3_to_matrix(sim["tgt_from_src"])
        s = float(np.cbrt(np.linalg.det(M[:3, :3])))
        res = src @ M[:3, :3].T + M[:3, 3] - tgt
        sigma = float(np.sqrt((res**2).sum() / max(3 * len(src) - 7, 1)))
        report["roll_std_rad"] = roll_std = sigma / max(s * sv[1], 1e-12)
        down = float(np.mean(views, axis=0) @ M[:3, :3].T[:, 2]) < 0
        if roll_std <= MAX_ROLL_STD_RAD and down:
            return M, report
        report["degenerate_line"] = True
        report["note"] = (f"the flight-log Sim3 leaves the roll about the line to the GPS noise (+-{np.degrees(roll_std):.0f}"
                          f" deg{'' if down else ', cameras looking up'}); used the line + ground-plane construction")  # fmt: skip
    return align_line(src, tgt, ground, views), report


def align_line(src: np.ndarray, tgt: np.ndarray, ground: np.ndarray, views: np.ndarray | None = None) -> np.ndarray:
    """Similarity (4x4) from camera centres ``src`` (N, 3, model frame) to positions ``tgt``
    (N, 3, world, z up) on a straight flight line, where the roll about the line is free: the
    line direction and scale come from the trajectories, the roll from the model's ground
    (``ground``: (M, 3) model points) whose plane normal is mapped to world up. Up is the side
    the cameras look away from (``views``: (N, 3) optical axes, model frame; a UAV camera looks
    down, nadir or oblique); without them, the side of the cameras' centroid."""
    cs, cg = src.mean(0), tgt.mean(0)
    _, _, Vs = np.linalg.svd(src - cs)
    _, _, Vg = np.linalg.svd(tgt - cg)
    ds, dg = Vs[0], Vg[0]
    if np.dot((src - cs) @ ds, (tgt - cg) @ dg) < 0:
        dg = -dg
    # The slope of the positions along the line on the centres along it: GPS noise in ``tgt``
    # scatters it but, unlike a ratio of spreads, does not inflate it.
    along_s, along_t = (src - cs) @ ds, (tgt - cg) @ dg
    scale = float(np.dot(along_s, along_t) / np.dot(along_s, along_s))
    med = np.median(ground, axis=0)
    r = np.linalg.norm(ground - med, axis=1)
    _, _, Vp = np.linalg.svd(ground[r <= np.percentile(r, 90)] - med)
    n = Vp[2]
    if (np.mean(views, axis=0) @ n > 0) if views is not None else (np.dot(cs - med, n) < 0):
        n = -n  # the cameras look down at the ground, from above it

    def frame(a, b):
        u2 = b - np.dot(b, a) * a
        u2 /= np.linalg.norm(u2)
        return np.stack([a, u2, np.cross(a, u2)], axis=1)

    R = frame(dg, np.array([0.0, 0.0, 1.0])) @ frame(ds, n).T
    return sim3_matrix(scale, R, cg - scale * R @ cs)
