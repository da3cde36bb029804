"""Stage ``georeg``: the SfM model in the scene's projected CRS minus its global shift.

Pipeline (the paper aligned to LiDAR with manual correspondences, then ICP; here the
correspondences come from GCPs or the flight log):

1. **initial similarity**

   * GCPs (OpenDroneMap ``gcp_list.txt``: a CRS line, then ``geo_x geo_y geo_z im_x im_y
     image_name [gcp_name]``): every GCP seen in two or more registered frames is triangulated
     in the model (``pycolmap.estimate_triangulation``), then
     ``pycolmap.estimate_sim3d_robust`` (LO-RANSAC) maps model -> world;
   * otherwise the flight log (GPS per frame): camera centres -> GPS positions. A straight
     flight line leaves the roll about the line free (DESIGN.md section 7: the Sim3 is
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

The LiDAR is read with laspy in chunks (LAZ through lazrs) and cropped to the area of the
reconstruction, so tiles of hundreds of millions of points do not fill the memory.

Outputs: ``model/`` (COLMAP binary in world coordinates), ``georeg.json``, ``inliers.npy``
(ids of the SfM points that survived the outlier removal).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..store import atomic_write_bytes, atomic_write_json

__all__ = [
    "PRESETS",
    "confs",
    "main",
    "GcpFile",
    "read_gcp_file",
    "read_flightlog",
    "lidar_crs",
    "read_lidar",
    "scaled_icp",
    "align_line",
    "sim3_from_matrix",
    "sim3_matrix",
    "statistical_outlier_removal",
]

PRESETS = {
    # GCPs (or the flight log) for the start, then ICP to the LiDAR.
    "gcp-icp": {
        "icp_voxels": [8.0, 4.0, 2.0, 1.0, 0.5, 0.25],
        "icp_max_corr_factor": 2.5,
        "icp_iterations": 40,
        "icp_max_scale_change": 0.05,
        "refine_scale": True,
        "refine_dists_m": [2.0, 1.0, 0.5],
        "refine_sigma_lidar_m": 0.1,
        "refine_sigma_gcp_m": 0.05,
        "refine_voxel_m": 1.0,
        "refine_max_scale_change": 0.02,
        "sor_neighbors": 20,
        "sor_std_ratio": 2.0,
        "min_track_length": 3,
        "max_reproj_error": 2.0,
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
    "none": {},
}
confs = PRESETS
STABLE_DEFAULT = None  # all classes unless the recipe says which


# -- similarity helpers ----------------------------------------------------------------------
def sim3_matrix(scale: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = scale * np.asarray(R)
    M[:3, 3] = t
    return M


def sim3_from_matrix(M: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, R, t) of a 4x4 similarity (the scale is the cube root of det)."""
    A = np.asarray(M)[:3, :3]
    s = float(np.cbrt(np.linalg.det(A)))
    U, _, Vt = np.linalg.svd(A / s)
    R = U @ Vt
    return s, R, np.asarray(M)[:3, 3].copy()


def _apply(M, pts):
    return pts @ M[:3, :3].T + M[:3, 3]


def _pycolmap_sim3(M):
    import pycolmap

    s, R, t = sim3_from_matrix(M)
    return pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t)


def _sim3_to_matrix(sim) -> np.ndarray:
    M = np.eye(4)
    M[:3, :4] = np.asarray(sim.matrix())
    return M


# -- inputs ----------------------------------------------------------------------------------
def _crs(text: str, where: str):
    """A CRS from a GCP file line or a recipe entry. ODM also writes 'WGS84 UTM 32N'."""
    import pyproj

    s = text.strip()
    import re

    m = re.fullmatch(r"WGS84 UTM (\d{1,2})([NS])", s, flags=re.I)
    if m:
        s = f"EPSG:{32600 + int(m.group(1)) if m.group(2).upper() == 'N' else 32700 + int(m.group(1))}"
    try:
        return pyproj.CRS.from_user_input(s)
    except Exception:  # pyproj.exceptions.CRSError
        raise InputError(f"{where}: not a coordinate reference system pyproj knows: {text.strip()!r}") from None


@dataclass
class GcpFile:
    path: Path
    crs: object  # pyproj.CRS
    rows: list[dict]  # geo (3,), uv (2,), image, name, line


def read_gcp_file(path: str | Path) -> GcpFile:
    """Parse an OpenDroneMap GCP file. Errors name the file and line."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: GCP file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read the GCP file ({e})") from None
    lines = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"{path}: empty GCP file")
    n0, first = lines[0]
    crs = _crs(first, f"{path}: line {n0} (the CRS line)")
    rows = []
    for n, ln in lines[1:]:
        parts = ln.split()
        if len(parts) < 6:
            raise InputError(f"{path}: line {n}: expected 'geo_x geo_y geo_z im_x im_y image_name [gcp_name]', got {ln!r}")
        try:
            geo = np.array([float(v) for v in parts[:3]])
            uv = np.array([float(v) for v in parts[3:5]])
        except ValueError:
            raise InputError(f"{path}: line {n}: coordinates must be numbers, got {ln!r}") from None
        name = parts[6] if len(parts) > 6 else f"{geo[0]:.3f},{geo[1]:.3f},{geo[2]:.3f}"
        rows.append({"geo": geo, "uv": uv, "image": parts[5], "name": name, "line": n})
    if crs.is_geographic:
        raise InputError(f"{path}: line {n0}: GCPs must be in a projected CRS, got {crs.name}")
    return GcpFile(path, crs, rows)


_FL_COLS = {
    "frame": ("frame", "frame_index", "index", "frame_id", "idx"),
    "time": ("time", "time_s", "t", "timestamp", "seconds"),
    "lat": ("lat", "latitude", "lat_deg"),
    "lon": ("lon", "lng", "long", "longitude", "lon_deg"),
    "alt": ("alt", "altitude", "alt_m", "abs_alt_m", "abs_alt", "height", "h", "height_m", "elevation",
            "ellipsoidal_height_m", "altitude_m", "alt_ellipsoid", "gps_alt_m"),
    "x": ("x", "easting", "e", "x_m"),
    "y": ("y", "northing", "n", "y_m"),
    "z": ("z", "z_m", "up"),
}


def read_flightlog(path: str | Path) -> dict[str, np.ndarray]:
    """A flight-log CSV: per row an image name, a frame index and/or a time, and lat/lon/alt
    (or x/y/z). Column names are matched case-insensitively against common spellings; rows
    without an image (e.g. the take-off record) are kept for time interpolation."""
    import csv

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(f"{path}: cannot read the flight log ({e.strerror})") from None
    rows = list(csv.reader(line for line in text.splitlines() if line.strip() and not line.startswith("#")))
    if len(rows) < 2:
        raise InputError(f"{path}: flight log has no data rows")
    header = [h.strip().lower() for h in rows[0]]
    cols = {}
    for key, names in _FL_COLS.items():
        for nm in names:
            if nm in header:
                cols[key] = header.index(nm)
                break
    has_geo = {"lat", "lon", "alt"} <= cols.keys()
    has_xyz = {"x", "y", "z"} <= cols.keys()
    img_col = next((header.index(n) for n in ("image", "image_name", "filename", "file") if n in header), None)
    if not (has_geo or has_xyz) or not ({"frame", "time"} & cols.keys() or img_col is not None):
        raise InputError(
            f"{path}: flight log needs an image, frame or time column and lat/lon/alt (or x/y/z) "
            f"columns; header is {rows[0]}"
        )
    out = {}
    if img_col is not None:
        out["image"] = np.array([r[img_col].strip() if img_col < len(r) else "" for r in rows[1:]])
    try:
        for key, c in cols.items():
            out[key] = np.array([float(r[c]) for r in rows[1:]])
    except (ValueError, IndexError) as e:
        raise InputError(f"{path}: flight log has a non-numeric or missing value ({e})") from None
    out["geographic"] = np.array(has_geo)
    return out


def lidar_crs(path: str | Path):
    """The CRS of a LAS/LAZ file from its header VLRs (None if it has none). Raises
    :class:`InputError` naming the file when it is not a readable LAS/LAZ."""
    import laspy

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: LiDAR file not found")
    try:
        with laspy.open(str(path)) as f:
            hdr = f.header
            try:
                return hdr.parse_crs()
            except Exception:  # a malformed CRS VLR: treat as absent, the recipe must say
                return None
    except (laspy.errors.LaspyException, OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable LAS/LAZ file ({e})") from None


def read_lidar(paths, *, shift, bbox=None, classes=None, height_offset=0.0, chunk=2_000_000):
    """Points (N, 3) float64 in the world frame (CRS minus ``shift``), classes (N,) uint8.

    ``bbox`` = (xmin, ymin, xmax, ymax) in the world frame crops while reading chunks;
    ``classes`` keeps only those ASPRS classes."""
    import laspy

    shift = np.asarray(shift, dtype=np.float64)
    pts, cls = [], []
    for p in paths:
        try:
            with laspy.open(str(p)) as f:
                h = f.header
                if bbox is not None:
                    if (h.maxs[0] - shift[0] < bbox[0] or h.mins[0] - shift[0] > bbox[2]
                            or h.maxs[1] - shift[1] < bbox[1] or h.mins[1] - shift[1] > bbox[3]):  # fmt: skip
                        continue
                for ch in f.chunk_iterator(chunk):
                    x = np.asarray(ch.x, dtype=np.float64) - shift[0]
                    y = np.asarray(ch.y, dtype=np.float64) - shift[1]
                    z = np.asarray(ch.z, dtype=np.float64) - shift[2] + height_offset
                    c = np.asarray(ch.classification, dtype=np.uint8)
                    keep = np.ones(len(x), bool)
                    if bbox is not None:
                        keep &= (x >= bbox[0]) & (x <= bbox[2]) & (y >= bbox[1]) & (y <= bbox[3])
                    if classes is not None:
                        keep &= np.isin(c, classes)
                    pts.append(np.c_[x[keep], y[keep], z[keep]])
                    cls.append(c[keep])
        except (laspy.errors.LaspyException, OSError, ValueError) as e:
            raise InputError(f"{p}: not a readable LAS/LAZ file ({e})") from None
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, np.uint8)
    return np.concatenate(pts), np.concatenate(cls)


def _lidar_bounds(paths):
    import laspy

    mins, maxs = [], []
    for p in paths:
        with laspy.open(str(p)) as f:
            mins.append(f.header.mins)
            maxs.append(f.header.maxs)
    return np.min(mins, axis=0), np.max(maxs, axis=0)


# -- clouds ----------------------------------------------------------------------------------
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
               iterations=40, progress=None, with_scaling: bool = True) -> tuple[np.ndarray, list[dict]]:  # fmt: skip
    """Coarse-to-fine scaled ICP (open3d point-to-point with scaling) of ``src`` onto ``tgt`` from
    ``init`` (4x4 similarity). Returns the similarity and one report per level (voxel, max
    correspondence distance, fitness, inlier RMSE, scale)."""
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
        if res.fitness > 0:  # no correspondence at all leaves the estimate where it was
            # open3d sums with TBB in a thread-dependent order: the last bits differ between
            # runs. Rounding far below any physical meaning keeps builds byte-identical.
            T = np.round(np.asarray(res.transformation), 9)
        levels.append({"voxel_m": v, "max_corr_m": dist, "fitness": round(float(res.fitness), 9),
                       "inlier_rmse_m": round(float(res.inlier_rmse), 9), "scale": sim3_from_matrix(T)[0],
                       "kind": ("scaled" if with_scaling else "rigid") + " point-to-point (open3d)"})  # fmt: skip
        if progress:
            progress(levels[-1])
    return T, levels


def lidar_normals(pts: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """Unit normals of a LiDAR cloud (open3d: PCA of the neighbours within ``radius``)."""
    import open3d as o3d

    pc = _o3d_cloud(pts)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    return np.asarray(pc.normals)


def robust_refine(src: np.ndarray, tgt: np.ndarray, tgt_normals: np.ndarray, init: np.ndarray, *,
                  gcp_src=None, gcp_tgt=None, dists=(2.0, 1.0, 0.5), sigma_lidar=0.1, sigma_gcp=0.05,
                  tukey=3.0, voxel=1.0, iterations=15, scale=True, tree=None) -> tuple[np.ndarray, dict]:  # fmt: skip
    """Robust refinement of a similarity: Gauss-Newton on point-to-plane distances from ``src``
    (model frame) to the LiDAR (``tgt`` with normals), Tukey-weighted at ``tukey`` sigma, plus
    the GCPs as point constraints when given.

    Why not the open3d ICP alone: on flat ground the LiDAR pins height and tilt but hardly the
    horizontal position (only walls and roof edges do, and an airborne scan samples walls on
    one side only), so point-to-point ICP drifted 0.2 m sideways on the synthetic scenes while
    the GCPs alone were within 0.1 m. Here the LiDAR residuals are thinned to one per
    ``voxel`` (neighbouring points share their errors) and weighted by ``sigma_lidar``, the
    GCPs by ``sigma_gcp``, so each source decides the directions it actually measures.
    ``scale=False`` keeps the scale (a rigid refinement)."""
    from scipy.spatial import cKDTree

    tree = tree or cKDTree(tgt)
    M = np.asarray(init, dtype=np.float64).copy()
    use_gcp = gcp_src is not None and len(gcp_src) > 0
    n_used = 0
    for dmax in dists:
        for _ in range(iterations):
            P = _apply(M, src)
            if voxel:
                key = np.floor(P / voxel).astype(np.int64)
                _, first = np.unique(key, axis=0, return_index=True)
                P = P[np.sort(first)]
            dd, nn = tree.query(P, distance_upper_bound=dmax, workers=1)
            ok = np.isfinite(dd)
            P, q, n = P[ok], tgt[nn[ok]], tgt_normals[nn[ok]]
            c = P.mean(0) if len(P) else np.zeros(3)
            pc = P - c
            r = np.einsum("ij,ij->i", P - q, n) / sigma_lidar
            w = np.where(np.abs(r) < tukey, (1 - (r / tukey) ** 2) ** 2, 0.0)
            J = np.c_[np.cross(pc, n), n, np.einsum("ij,ij->i", n, pc)] / sigma_lidar
            A = (J * w[:, None]).T @ J
            b = -(J * w[:, None]).T @ r
            if use_gcp:
                Gp = _apply(M, gcp_src)
                gc = Gp - c
                for ax in range(3):
                    e = np.zeros(3)
                    e[ax] = 1.0
                    Jg = np.c_[np.cross(gc, e), np.tile(e, (len(gc), 1)), gc[:, ax]] / sigma_gcp
                    A += Jg.T @ Jg
                    b -= Jg.T @ ((Gp - gcp_tgt)[:, ax] / sigma_gcp)
            if not scale:
                A, b = A[:6, :6], b[:6]
            x = np.linalg.lstsq(A, b, rcond=None)[0]
            sig = x[6] if scale else 0.0
            U = np.eye(4)
            U[:3, :3] = (1 + sig) * _rotvec(x[:3])
            U[:3, 3] = c + x[3:6] - U[:3, :3] @ c
            M = U @ M
            n_used = int((w > 0).sum())
            if np.linalg.norm(x) < 1e-9:
                break
    return M, {"kind": "robust point-to-plane (Tukey) + GCPs" if use_gcp else "robust point-to-plane (Tukey)",
               "refines": "similarity" if scale else "rigid", "lidar_residuals": n_used,
               "gcps": int(len(gcp_src)) if use_gcp else 0, "sigma_lidar_m": sigma_lidar,
               "sigma_gcp_m": sigma_gcp, "voxel_m": voxel, "max_corr_m": list(dists), "scale": sim3_from_matrix(M)[0]}  # fmt: skip


def _rotvec(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def _dist_stats(d: np.ndarray) -> dict:
    if len(d) == 0:
        return {"n": 0}
    return {"n": int(len(d)), "mean_m": float(np.mean(d)), "median_m": float(np.median(d)),
            "p80_m": float(np.percentile(d, 80)), "p95_m": float(np.percentile(d, 95))}  # fmt: skip


# -- initial alignment -----------------------------------------------------------------------
def _match_image(name: str, frames: list[dict]) -> list[dict]:
    """Frames whose source file is the GCP row's image (full relative path, or a suffix)."""
    name = name.replace("\\", "/").lstrip("./")
    hits = [f for f in frames if f["source"] == name or f["source"].endswith("/" + name)]
    if not hits and "/" in name:
        # "seq/000012.png" style: sequence name + file name
        seq, base = name.split("/", 1)[0], name.rsplit("/", 1)[-1]
        hits = [f for f in frames if f["sequence"] == seq and f["source"].rsplit("/", 1)[-1] == base]
    return hits


def _gcp_init(gcps: GcpFile, spec, conf, rec, frames_info, sfm_info, shift, height_offset):
    import pycolmap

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
    names, src, tgt, per = [], [], [], []
    topt = pycolmap.EstimateTriangulationOptions()
    topt.ransac.max_error = np.radians(0.5)  # angular, ~4 px at 512x1024
    topt.ransac.random_seed = 0
    for name in sorted(obs):
        o = obs[name]
        if len(o) < 2:
            per.append({"name": name, "views": len(o), "used": False, "why": "seen in fewer than 2 registered frames"})
            continue
        res = pycolmap.estimate_triangulation(np.array([x[0] for x in o]), [x[1].cam_from_world() for x in o],
                                              [x[2] for x in o], topt)  # fmt: skip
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
    M = _sim3_to_matrix(sim["tgt_from_src"])
    inl = np.asarray(sim["inlier_mask"], dtype=bool)
    report["inliers"] = int(inl.sum())
    report["outliers"] = [n for n, ok in zip(names, inl, strict=True) if not ok]
    # Only the RANSAC inliers go on to the refinement.
    report["_src"], report["_tgt"], report["_names"] = src[inl], tgt[inl], [n for n, ok in zip(names, inl, strict=True) if ok]
    return M, report


def _flightlog_init(recipe, conf, rec, frames_info, shift):
    """Camera centres -> GPS positions, robust to a straight flight line."""
    import pycolmap
    import pyproj

    fl = recipe.georef.flightlog
    tf = None
    src, tgt = [], []
    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    frames_by_seq: dict[str, list[dict]] = {}
    for f in frames_info["frames"]:
        frames_by_seq.setdefault(f["sequence"], []).append(f)
    for seq in recipe.sequences:
        path = recipe.resolve(fl.files.format(sequence=seq.name))
        log = read_flightlog(path)
        crs = _crs(fl.crs, f"{recipe.name}: georef.flightlog.crs")
        if tf is None:
            tf = pyproj.Transformer.from_crs(crs, pyproj.CRS.from_user_input(recipe.location.crs), always_xy=True)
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
            im = by_name.get(str(Path(f["image"]).relative_to("images")))
            if im is None:
                continue
            g = by_file.get(Path(f["source"].split("#")[0]).name) if "#" not in f["source"] else None
            if g is None and key is not None:
                k = f["index"] if "frame" in log else f["time_s"]
                if k is None or k < key[0] or k > key[-1]:
                    continue
                g = np.array([np.interp(k, key, kpos[:, j]) for j in range(3)])
            if g is None:
                continue
            src.append(im.projection_center())
            tgt.append(g)
    if len(src) < 3:
        return None, {"error": f"only {len(src)} registered frames have a flight-log position"}
    src, tgt = np.array(src), np.array(tgt)
    sv = np.linalg.svd(src - src.mean(0), compute_uv=False)
    degenerate = bool(sv[1] < 0.05 * sv[0])
    report = {"frames": len(src), "degenerate_line": degenerate, "_src": src, "_tgt": tgt}
    if not degenerate:
        ro = pycolmap.RANSACOptions()
        ro.max_error = float(conf["flightlog_ransac_m"])
        ro.random_seed = 0
        sim = pycolmap.estimate_sim3d_robust(src, tgt, ro)
        if sim is not None and "tgt_from_src" in sim:
            return _sim3_to_matrix(sim["tgt_from_src"]), report
        report["note"] = "robust Sim3 failed; used the line + ground-plane construction"
    pts = np.array([p.xyz for p in rec.points3D.values()])
    return align_line(src, tgt, pts), report


def align_line(src: np.ndarray, tgt: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """Similarity (4x4) from camera centres ``src`` (N, 3, model frame) to positions ``tgt``
    (N, 3, world, z up) on a straight flight line, where the roll about the line is free: the
    line direction and scale come from the trajectories, the roll from the model's ground
    (``ground``: (M, 3) model points) whose plane normal is mapped to world up, on the side of
    the cameras."""
    cs, cg = src.mean(0), tgt.mean(0)
    _, _, Vs = np.linalg.svd(src - cs)
    _, _, Vg = np.linalg.svd(tgt - cg)
    ds, dg = Vs[0], Vg[0]
    if np.dot((src - cs) @ ds, (tgt - cg) @ dg) < 0:
        dg = -dg
    scale = float(np.std((tgt - cg) @ dg) / np.std((src - cs) @ ds))
    med = np.median(ground, axis=0)
    r = np.linalg.norm(ground - med, axis=1)
    _, _, Vp = np.linalg.svd(ground[r <= np.percentile(r, 90)] - med)
    n = Vp[2]
    if np.dot(cs - med, n) < 0:  # the cameras are above the ground
        n = -n

    def frame(a, b):
        u2 = b - np.dot(b, a) * a
        u2 /= np.linalg.norm(u2)
        return np.stack([a, u2, np.cross(a, u2)], axis=1)

    R = frame(dg, np.array([0.0, 0.0, 1.0])) @ frame(ds, n).T
    return sim3_matrix(scale, R, cg - scale * R @ cs)


# -- the stage -------------------------------------------------------------------------------
def resolve_shift(recipe) -> np.ndarray:
    """The scene's global shift: the recipe's, or (``auto``) the LiDAR's (or GCPs') centre
    rounded to 1 km in x/y and 0 in z, so it is the same on every run."""
    gs = recipe.location.global_shift
    if gs != "auto":
        return np.asarray(gs, dtype=np.float64)
    g = recipe.georef
    if g.lidar is not None:
        lo, hi = _lidar_bounds(recipe.resolve_glob(g.lidar.files))
        c = (lo + hi) / 2
    elif g.gcp is not None:
        c = np.mean([r["geo"] for r in read_gcp_file(recipe.resolve(g.gcp.file)).rows], axis=0)
    else:
        return np.zeros(3)
    return np.array([np.round(c[0] / 1000) * 1000, np.round(c[1] / 1000) * 1000, 0.0])


def main(conf: dict, recipe, frames_dir: Path, sfm_dir: Path, out: Path, overwrite: bool = False,
         *, checkpoint=None, progress=None) -> Path:  # fmt: skip
    """Georeference the ``sfm`` model; returns ``out/georeg.json``."""
    import pycolmap
    from scipy.spatial import cKDTree

    from .frames import read_frames_json

    out = Path(out)
    if (out / "georeg.json").exists() and not overwrite:
        return out / "georeg.json"
    out.mkdir(parents=True, exist_ok=True)
    tick = checkpoint or (lambda: None)
    say = progress or (lambda msg: None)
    frames_info = read_frames_json(frames_dir)
    sfm_info = json.loads((Path(sfm_dir) / "sfm.json").read_text())
    rec = pycolmap.Reconstruction(str(Path(sfm_dir) / "model"))
    shift = resolve_shift(recipe)
    g = recipe.georef
    report: dict = {"crs": recipe.location.crs, "global_shift": [float(v) for v in shift],
                    "vertical_datum": recipe.location.vertical_datum, "preset": g.preset}  # fmt: skip

    # SfM points that qualify for alignment (and, later, for sparse depth).
    ids = np.array(sorted(rec.points3D), dtype=np.int64)
    xyz = np.array([rec.points3D[i].xyz for i in ids]) if len(ids) else np.zeros((0, 3))
    tl = np.array([rec.points3D[i].track.length() for i in ids])
    err = np.array([rec.points3D[i].error for i in ids])
    good = (tl >= conf.get("min_track_length", 3)) & (err <= conf.get("max_reproj_error", 2.0))
    keep = np.flatnonzero(good)[statistical_outlier_removal(xyz[good], conf.get("sor_neighbors", 20),
                                                            conf.get("sor_std_ratio", 2.0))]  # fmt: skip
    report["sor"] = {"points": int(len(ids)), "track_and_error_ok": int(good.sum()), "kept": int(len(keep))}
    tick()

    if g.preset == "none":
        M = np.eye(4)
        report["note"] = "no georeferencing: SfM frame, arbitrary scale"
    else:
        M, init = None, None
        if g.gcp is not None:
            gcps = read_gcp_file(recipe.resolve(g.gcp.file))
            from .recipe import _same_crs

            if not _same_crs(gcps.crs, recipe.location.crs):
                raise InputError(f"{gcps.path}: line 1: GCP CRS is {gcps.crs.name}, the scene's CRS is "
                                 f"{recipe.location.crs} (location.crs in {recipe.name})")  # fmt: skip
            M, init = _gcp_init(gcps, g.gcp, conf, rec, frames_info, sfm_info, shift, g.gcp.height_offset_m)
            gcp_pts = (init.pop("_src", None), init.pop("_tgt", None), init.pop("_names", None))
            report["init"] = {"method": "gcp", **init}
        fl_pts = None
        if M is None and g.flightlog is not None:
            M, init2 = _flightlog_init(recipe, conf, rec, frames_info, shift)
            fl_pts = (init2.pop("_src", None), init2.pop("_tgt", None))
            report["init"] = {"method": "flightlog", **init2, "gcp_attempt": report.get("init")}
        if M is None:
            from .common import BuildError

            raise BuildError(f"{recipe.name}: georeferencing has no initial alignment: "
                             f"{(report.get('init') or {}).get('error', 'no GCPs or flight log')}")  # fmt: skip
        report["init"]["scale"] = sim3_from_matrix(M)[0]
        say(f"initial alignment: {report['init']['method']}, scale {report['init']['scale']:.4f}")
        tick()

        src = _apply(M, xyz[keep])
        lo, hi = src.min(0) - conf["lidar_margin_m"], src.max(0) + conf["lidar_margin_m"]
        lid = g.lidar
        L, C = read_lidar(recipe.resolve_glob(lid.files), shift=shift, bbox=(lo[0], lo[1], hi[0], hi[1]),
                          height_offset=lid.height_offset_m)  # fmt: skip
        if len(L) == 0:
            raise InputError(f"{recipe.name}: no LiDAR points of {lid.files} lie under the reconstruction "
                             "after the initial alignment (wrong CRS, shift or GCPs?)")  # fmt: skip
        stable = np.isin(C, lid.classes) if lid.classes else np.ones(len(C), bool)
        tree_all = cKDTree(L)
        d0, nn = tree_all.query(src, k=1, workers=1)
        # The vertical offset between the start and the LiDAR: tens of metres is a datum
        # mismatch (geoid ~40-50 m in Europe), not something ICP should bridge.
        dz = np.median(src[:, 2] - L[nn, 2])
        report["init"]["median_distance_to_lidar_m"] = float(np.median(d0))
        report["init"]["median_dz_to_lidar_m"] = float(dz)
        if abs(dz) > conf["max_init_offset_m"]:
            raise InputError(
                f"{recipe.name}: after the initial alignment the reconstruction sits {dz:+.1f} m above "
                f"the LiDAR (median); the heights of the {report['init']['method']} and of the LiDAR "
                "are in different vertical datums? Set georef.*.vertical_datum / height_offset_m."
            )
        # Source points whose nearest LiDAR point is of an unstable class are left out.
        src_ok = stable[nn] if lid.classes else np.ones(len(src), bool)
        T, levels = scaled_icp(xyz[keep][src_ok], L[stable], M, voxels=conf["icp_voxels"],
                               max_corr_factor=conf["icp_max_corr_factor"], iterations=conf["icp_iterations"],
                               progress=lambda lv: say(f"ICP {lv['voxel_m']:g} m: fitness {lv['fitness']:.3f} "
                                                       f"rmse {lv['inlier_rmse_m']:.3f} scale {lv['scale']:.5f}"))  # fmt: skip
        s_icp, s0 = sim3_from_matrix(T)[0], report["init"]["scale"]
        icp_rejected = False
        if abs(s_icp / s0 - 1) > conf["icp_max_scale_change"]:
            # Flat ground with little structure leaves the scale of point-to-point ICP free (it
            # drifted by 40 % on a small synthetic scene): trust the start's scale instead.
            say(f"scaled ICP moved the scale by {s_icp / s0 - 1:+.1%}; rigid ICP from the start instead")
            T, lv2 = scaled_icp(xyz[keep][src_ok], L[stable], M, voxels=conf["icp_voxels"],
                                max_corr_factor=conf["icp_max_corr_factor"], iterations=conf["icp_iterations"],
                                with_scaling=False)  # fmt: skip
            levels.append({"rejected": f"scaled ICP changed the scale by {s_icp / s0 - 1:+.2%}"})
            icp_rejected = True
            levels += lv2
        tick()
        Ls = L[stable]
        gsrc, gtgt = (gcp_pts[0], gcp_pts[1]) if report["init"]["method"] == "gcp" else (None, None)
        # Point-to-plane residuals alone shrink with the scale (a cloud collapsed onto one plane
        # fits perfectly): the scale is refined only where GCPs hold it.
        with_scale = bool(conf["refine_scale"]) and gsrc is not None and len(gsrc) >= 3
        M, ref = robust_refine(xyz[keep][src_ok], Ls, lidar_normals(Ls), T, gcp_src=gsrc, gcp_tgt=gtgt,
                               dists=conf["refine_dists_m"], sigma_lidar=conf["refine_sigma_lidar_m"],
                               sigma_gcp=conf["refine_sigma_gcp_m"], voxel=conf["refine_voxel_m"],
                               scale=with_scale)  # fmt: skip
        ds = sim3_from_matrix(M)[0] / sim3_from_matrix(T)[0] - 1
        if abs(ds) > conf["refine_max_scale_change"]:
            ref["rejected"] = f"scale changed by {ds:+.2%}; kept the ICP result"
            M = T
        levels.append(ref)
        say(f"robust refinement ({ref['kind']}, {ref['refines']}): scale {sim3_from_matrix(M)[0]:.5f}"
            + (f" - {ref['rejected']}" if "rejected" in ref else ""))
        report["icp"] = {"levels": levels, "source_points": int(src_ok.sum()), "target_points": int(stable.sum()),
                         "stable_classes": lid.classes}  # fmt: skip
        tick()
        fin = _apply(M, xyz[keep])
        d_all, _ = tree_all.query(fin, k=1, workers=1)
        tree_st = cKDTree(L[stable]) if lid.classes else tree_all
        d_st, _ = tree_st.query(_apply(M, xyz[keep][src_ok]), k=1, workers=1)
        report["residuals"] = {"sfm_to_lidar_all": _dist_stats(d_all), "sfm_to_lidar_stable": _dist_stats(d_st)}
        warnings = []
        med = report["residuals"]["sfm_to_lidar_stable"].get("median_m")
        if med is not None and med > conf.get("warn_residual_m", 1.0):
            warnings.append(f"SfM->LiDAR median distance {med:.2f} m > {conf.get('warn_residual_m', 1.0)} m: "
                            "the SfM model may be bent or wrongly merged")  # fmt: skip
        if icp_rejected:
            warnings.append(f"scaled ICP wanted to change the scale by {s_icp / s0 - 1:+.1%} (kept the start's)")
        init = report["init"]
        if init.get("method") == "gcp" and init.get("outliers") and len(init["outliers"]) >= init.get("inliers", 0):
            warnings.append(f"{len(init['outliers'])} of {len(init['outliers']) + init.get('inliers', 0)} GCPs "
                            "disagree with the similarity (outliers)")  # fmt: skip
        report["warnings"] = warnings
        for w in warnings:
            say(f"WARNING: {w}")
        if report["init"]["method"] == "gcp" and gcp_pts[0] is not None:
            r = _apply(M, gcp_pts[0]) - gcp_pts[1]
            report["residuals"]["gcp"] = {
                "rmse_m": float(np.sqrt(np.mean(np.sum(r**2, 1)))),
                "per_gcp": {n: [float(v) for v in e] for n, e in zip(gcp_pts[2], r, strict=True)},
            }
        if fl_pts is not None and fl_pts[0] is not None:
            r = _apply(M, fl_pts[0]) - fl_pts[1]  # camera centres vs the logged GPS positions
            report["residuals"]["flightlog"] = {
                "horizontal_median_m": float(np.median(np.linalg.norm(r[:, :2], axis=1))),
                "vertical_median_m": float(np.median(r[:, 2])), "frames": int(len(r))}  # fmt: skip
        # AGL: camera height over the LiDAR ground (class 2) below it.
        ground = L[C == 2] if np.any(C == 2) else L
        gtree = cKDTree(ground[:, :2])
        agl = {}
        for iid in sorted(rec.reg_image_ids()):
            c = _apply(M, rec.images[iid].projection_center()[None])[0]
            nb = gtree.query_ball_point(c[:2], conf["agl_radius_m"])
            agl[rec.images[iid].name] = float(c[2] - np.median(ground[nb, 2])) if nb else None
        report["agl_m"] = agl
    s, R, t = sim3_from_matrix(M)
    report["sim3"] = {"scale": s, "rotation": R.tolist(), "translation": t.tolist(), "matrix": M.tolist(),
                      "maps": "SfM model -> world (CRS minus global_shift)"}  # fmt: skip
    rec.transform(_pycolmap_sim3(M))
    (out / "model").mkdir(exist_ok=True)
    rec.write_binary(str(out / "model"))
    import io

    buf = io.BytesIO()
    np.save(buf, ids[keep])
    atomic_write_bytes(out / "inliers.npy", buf.getvalue())
    atomic_write_json(out / "georeg.json", report)
    return out / "georeg.json"
