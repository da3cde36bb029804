"""The synthetic world's references, written in the formats real users have
(``docs/conventions.md``):

* :func:`scan_lidar` / :func:`write_lidar_tiles` - an airborne laser scan of the older epoch:
  parallel flight strips, an oscillating-mirror zigzag, range and position noise, last returns
  through canopies; LAS 1.4 point format 6 (LAS or LAZ) with a WKT CRS VLR (compound:
  projected + orthometric height), ASPRS classes, tiles named by their lower-left corner.
* :func:`make_gdem` / :func:`write_gdem` - a TanDEM-X-like 30 m EDEM crop in EPSG:4326 (1"
  latitude spacing, longitude spacing by latitude band), a surface model with ellipsoidal
  heights, float32 with nodata -32767, pixel-is-point.
* :func:`place_gcps` / :func:`gcp_observations` / :func:`write_gcp_list` - painted targets on
  open ground and OpenDroneMap's ``gcp_list.txt``.
* :func:`flight_log` / :func:`write_flight_log` - a GPS-like flight log CSV per sequence.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from ..store import atomic_write_bytes
from . import materials as M
from .rng import stream

__all__ = [
    "scan_lidar",
    "write_lidar_tiles",
    "tandem_lon_spacing_arcsec",
    "make_gdem",
    "write_gdem",
    "gdem_name",
    "place_gcps",
    "gcp_observations",
    "write_gcp_list",
    "flight_log",
    "write_flight_log",
    "GDEM_NODATA",
    "FLIGHTLOG_COLUMNS",
]

GDEM_NODATA = -32767.0
FLIGHTLOG_COLUMNS = ("time_s", "image", "lat", "lon", "abs_alt_m", "rel_alt_m")


# -- LiDAR -------------------------------------------------------------------------------------
def scan_lidar(world, area) -> dict:
    """Airborne scan of one area's content square in the LiDAR epoch. Returns world
    coordinates (N, 3) and per-point attributes (ASPRS class, returns, scan angle, ...)."""
    spec = world.preset.lidar
    rng = stream(world.seed, "lidar", area.spec.name)
    rho_strip = spec.density_per_m2 * (1 - spec.strip_overlap)  # overlap adds the rest
    step = 1.0 / np.sqrt(rho_strip)
    tmax = np.radians(spec.max_scan_angle_deg)
    x0, x1 = area.cx - area.half, area.cx + area.half
    y0, y1 = area.cy - area.half, area.cy + area.half
    hf = spec.flying_height_m
    z_air = float(np.nanmedian(world.terrain.H)) + hf
    swath = 2 * hf * np.tan(tmax)
    spacing = swath * (1 - spec.strip_overlap)
    n_strips = int(np.ceil((y1 - y0) / spacing)) + 1
    ys = (y0 + y1) / 2 + (np.arange(n_strips) - (n_strips - 1) / 2) * spacing
    J = int(np.ceil(swath / step))
    theta = np.linspace(-tmax, tmax, J)
    n_lines = int(np.ceil((x1 - x0 + 20) / step))
    line = np.arange(n_lines)
    # zigzag: the mirror sweeps left-right then right-left while the aircraft advances
    fwd = (line % 2 == 0)[:, None]
    jj = np.where(fwd, np.arange(J)[None, :], np.arange(J)[::-1][None, :]).ravel()
    along = ((x0 - 10) + step * (line[:, None] + np.arange(J)[None, :] / J)).ravel()
    sdir_all = np.repeat(fwd[:, 0], J)
    mats = world.mesh("lidar").mat
    mats_nv = world.mesh("lidar", vegetation=False).mat
    chunks = []
    for k, ys_k in enumerate(ys):
        a = theta[jj] + rng.normal(0, 2e-5, jj.size)
        ox = along + rng.normal(0, 0.02, jj.size)
        oy = ys_k + rng.normal(0, 0.02, jj.size)
        # keep pulses whose ground footprint lies in the area square
        gy = oy + np.tan(a) * hf
        keep = np.flatnonzero((gy >= y0) & (gy <= y1) & (ox >= x0) & (ox <= x1))
        n = len(keep)
        o = np.empty((n, 3))
        o[:, 0], o[:, 1], o[:, 2] = ox[keep], oy[keep], z_air
        ak = a[keep]
        d = np.empty((n, 3))
        d[:, 0], d[:, 1], d[:, 2] = 0.0, np.sin(ak), -np.cos(ak)
        edge = (jj[keep] == 0) | (jj[keep] == J - 1)
        sdir = sdir_all[keep]
        t, prim, _, _ = world.raycast(o, d, "lidar")
        hit = np.flatnonzero(prim >= 0)
        o, d, ak, t, prim, edge, sdir = (o[hit], d[hit], ak[hit], t[hit].astype(np.float64),
                                          prim[hit], edge[hit], sdir[hit])  # fmt: skip
        mat = mats[prim]
        xyz = o + d * t[:, None]
        last = np.isin(mat, M.VEGETATION) & (rng.random(len(t)) < spec.veg_last_return_prob)
        nret = np.where(last, 2, 1).astype(np.uint8)
        ret = np.ones(len(t), np.uint8)
        parts = [(xyz, d, mat, ret, nret, ak, edge, sdir)]
        li = np.flatnonzero(last)
        if len(li):
            # the last return of a canopy pulse: the same ray through a scene without vegetation
            t2, p2, _, _ = world.raycast(o[li], d[li], "lidar", vegetation=False)
            ok = p2 >= 0
            nret[li[~ok]] = 1
            lo = li[ok]
            xyz2 = o[lo] + d[lo] * t2[ok, None].astype(np.float64)
            parts.append((xyz2, d[lo], mats_nv[p2[ok]], np.full(len(lo), 2, np.uint8), nret[lo],
                          ak[lo], edge[lo], sdir[lo]))  # fmt: skip
        for xyz_, d_, mat_, ret_, nret_, a_, edge_, sdir_ in parts:
            m = len(xyz_)
            noisy = xyz_ + d_ * rng.normal(0, spec.range_noise_m, (m, 1))
            noisy[:, :2] += rng.normal(0, spec.horizontal_noise_m, (m, 2))
            chunks.append({"xyz": noisy, "mat": mat_, "cls": M.ASPRS_OF[mat_], "ret": ret_,
                           "nret": nret_, "angle": np.degrees(a_), "src": np.full(m, k + 1, np.uint16),
                           "dir": sdir_.astype(np.uint8), "edge": edge_.astype(np.uint8),
                           # adjusted GPS time: strips 10 minutes apart, 60 m/s along track
                           "time": 3.2e8 + k * 600.0 + (xyz_[:, 0] - x0) / 60.0})  # fmt: skip
    res = {key: np.concatenate([c[key] for c in chunks]) for key in chunks[0]}
    res["intensity"] = _intensity(res["mat"], rng)
    return res


def _intensity(mat: np.ndarray, rng) -> np.ndarray:
    """uint16 intensity: a per-class base reflectance, textured."""
    refl = np.full(M.N_MATERIALS, 0.25)
    refl[M.TERRAIN] = 0.3
    refl[list(M.VEGETATION)] = 0.45
    refl[list(M.BUILDING)] = 0.2
    refl[M.WATER] = 0.03
    refl[list(M.VEHICLE)] = 0.15
    return np.clip(refl[mat] * rng.uniform(0.7, 1.3, len(mat)) * 65535,
                   0, 65535).astype(np.uint16)  # fmt: skip


def _las_crs(world):
    import pyproj

    g = world.preset.geo
    return pyproj.CRS.from_user_input(f"{g.crs}+{g.vertical_crs.split(':')[1]}")


def write_lidar_tiles(world, scans: list[dict], out_dir: Path) -> list[str]:
    """Write the scans as LAS 1.4 tiles (point format 6) of ``tile_size_m`` in the projected
    CRS, unshifted coordinates, orthometric heights. Returns the file names (relative to
    ``out_dir``'s parent)."""
    import laspy
    from laspy.vlrs.known import WktCoordinateSystemVlr

    spec = world.preset.lidar
    xyz = np.concatenate([s["xyz"] for s in scans])
    attrs = {k: np.concatenate([s[k] for s in scans]) for k in scans[0] if k != "xyz"}
    # quantise to the LAS scale first, so a point's tile is decided on its stored coordinate
    E = np.round((xyz[:, 0] + world.global_shift[0]) * 100) / 100
    N = np.round((xyz[:, 1] + world.global_shift[1]) * 100) / 100
    Z = np.round((xyz[:, 2] + world.global_shift[2]) * 100) / 100
    ts = spec.tile_size_m
    te = np.floor(E / ts).astype(np.int64)
    tn = np.floor(N / ts).astype(np.int64)
    key = (te - te.min()) * (tn.max() - tn.min() + 1) + (tn - tn.min())
    order = np.argsort(key, kind="stable")  # keeps the scan order inside a tile
    ks, starts = np.unique(key[order], return_index=True)
    bounds = np.r_[starts, len(order)]
    crs = _las_crs(world)
    wkt = crs.to_wkt("WKT1_GDAL")
    names = []
    for k in range(len(ks)):
        sel = order[bounds[k] : bounds[k + 1]]
        ie, inn = te[sel[0]], tn[sel[0]]
        if len(sel) < 10:
            continue
        fmt = spec.formats[k % len(spec.formats)]
        hdr = laspy.LasHeader(point_format=6, version="1.4")
        hdr.scales = np.array([0.01, 0.01, 0.01])
        hdr.offsets = np.array([ie * ts, inn * ts, 0.0])
        hdr.vlrs.append(WktCoordinateSystemVlr(wkt))
        hdr.global_encoding.wkt = True
        hdr.system_identifier = "uavid3d.synth ALS"
        hdr.generating_software = "uavid3d.synth"
        # a fixed creation date keeps the bytes reproducible
        import datetime

        hdr.creation_date = datetime.date(2015, 6, 1)
        las = laspy.LasData(hdr)
        las.x = E[sel]
        las.y = N[sel]
        las.z = Z[sel]
        las.intensity = attrs["intensity"][sel]
        las.return_number = attrs["ret"][sel]
        las.number_of_returns = attrs["nret"][sel]
        las.classification = attrs["cls"][sel]
        las.scan_angle = np.round(attrs["angle"][sel] / 0.006).astype(np.int16)
        las.point_source_id = attrs["src"][sel]
        las.scan_direction_flag = attrs["dir"][sel]
        las.edge_of_flight_line = attrs["edge"][sel]
        las.gps_time = attrs["time"][sel]
        name = f"lidar/als_{int(ie * ts)}_{int(inn * ts)}.{fmt}"
        buf = io.BytesIO()
        if fmt == "laz":
            las.write(buf, do_compress=True, laz_backend=laspy.LazBackend.LazrsParallel)
        else:
            las.write(buf, do_compress=False)
        atomic_write_bytes(out_dir.parent / name, buf.getvalue())
        names.append(name)
    return names


# -- GDEM --------------------------------------------------------------------------------------
def tandem_lon_spacing_arcsec(lat: float) -> float:
    """TanDEM-X DEM longitude spacing by latitude band (arc-seconds)."""
    a = abs(lat)
    for lim, sp in ((50, 1.0), (60, 1.5), (70, 2.0), (80, 3.0), (85, 5.0)):
        if a < lim:
            return sp
    return 10.0


def gdem_name(lat: float, lon: float) -> str:
    ns = "N" if lat >= 0 else "S"
    ew = "E" if lon >= 0 else "W"
    return f"TDM1_EDEM_10_{ns}{int(abs(np.floor(lat))):02d}{ew}{int(abs(np.floor(lon))):03d}_EDEM_W84.tif"


def make_gdem(world) -> dict:
    """Posts of the GDEM over the terrain grid (minus a border). Each post = mean over its
    footprint of ``terrain + response * (surface - terrain)`` (buildings and vegetation seen
    partially, LiDAR-epoch objects), + N(0, noise_m), + the geoid offset (ellipsoidal)."""
    g = world.preset.gdem
    geo = world.preset.geo
    rng = stream(world.seed, "gdem")
    x0, y0, x1, y1 = world.terrain.extent
    inset = 60.0
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    lon_c, lat_c = world.to_lonlat(cx, cy)
    dlat = 1.0 / 3600
    dlon = tandem_lon_spacing_arcsec(float(lat_c)) / 3600
    corners = np.array(
        [
            [x0 + inset, y0 + inset],
            [x1 - inset, y0 + inset],
            [x1 - inset, y1 - inset],
            [x0 + inset, y1 - inset],
        ]
    )
    lons, lats = world.to_lonlat(corners[:, 0], corners[:, 1])
    # the bounding box of the inset rectangle's corners, shrunk to stay inside it
    lon0 = np.ceil(np.max(lons[[0, 3]]) / dlon) * dlon
    lon1 = np.floor(np.min(lons[[1, 2]]) / dlon) * dlon
    lat0 = np.ceil(np.max(lats[[0, 1]]) / dlat) * dlat
    lat1 = np.floor(np.min(lats[[2, 3]]) / dlat) * dlat
    nlon = int(round((lon1 - lon0) / dlon)) + 1
    nlat = int(round((lat1 - lat0) / dlat)) + 1
    post_lon = lon0 + dlon * np.arange(nlon)
    post_lat = lat1 - dlat * np.arange(nlat)  # north-up rows
    s = g.samples_per_post
    off = (np.arange(s) + 0.5) / s - 0.5
    LON = post_lon[None, :, None, None] + off[None, None, None, :] * dlon
    LAT = post_lat[:, None, None, None] + off[None, None, :, None] * dlat
    LON, LAT = np.broadcast_arrays(LON, LAT)
    x, y = world.from_lonlat(LON.ravel(), LAT.ravel())
    top, mat = world.dsm_height(x, y, "lidar")
    ter = world.surface_height(x, y)
    resp = np.ones(len(x))
    resp[np.isin(mat, M.BUILDING)] = g.building_response
    resp[np.isin(mat, M.VEGETATION)] = g.vegetation_response
    resp[np.isin(mat, M.VEHICLE)] = 0.0
    surf = ter + resp * (top - ter)
    truth = surf.reshape(nlat, nlon, s * s).mean(axis=2)
    noise = rng.normal(0, g.noise_m, truth.shape)
    heights = (truth + noise + geo.geoid_offset_m).astype(np.float32)
    return {"heights": heights, "lon0": float(lon0), "lat_top": float(lat1), "dlon": float(dlon),
            "dlat": float(dlat), "truth_orthometric": truth, "lat_c": float(lat_c), "lon_c": float(lon_c)}  # fmt: skip


def write_gdem(gd: dict, path: Path, world) -> None:
    import rasterio
    from affine import Affine

    H, W = gd["heights"].shape
    # pixel-is-point: post centres at multiples of the spacing, the raster edge half a pixel out
    transform = Affine(
        gd["dlon"],
        0.0,
        gd["lon0"] - gd["dlon"] / 2,
        0.0,
        -gd["dlat"],
        gd["lat_top"] + gd["dlat"] / 2,
    )
    buf = io.BytesIO()
    with rasterio.io.MemoryFile() as mem:
        with mem.open(driver="GTiff", width=W, height=H, count=1, dtype="float32", crs="EPSG:4326",
                      transform=transform, nodata=GDEM_NODATA) as ds:  # fmt: skip
            ds.write(gd["heights"], 1)
            ds.update_tags(AREA_OR_POINT="Point")
            ds.update_tags(VERTICAL_DATUM="WGS84 ellipsoid (EPSG:4979)", HEIGHT_UNIT="metre",
                           PRODUCT="TanDEM-X 30m EDEM-like synthetic crop (uavid3d.synth)")  # fmt: skip
            ds.update_tags(1, HEIGHT_TYPE="ellipsoidal")
        buf.write(mem.read())
    atomic_write_bytes(path, buf.getvalue())


# -- GCPs --------------------------------------------------------------------------------------
GCP_GROUND = (M.LAWN, M.PAVEMENT, M.PARKING, M.SIDEWALK, M.FIELD, M.MEADOW, M.GRAVEL, M.ASPHALT,
              M.SOIL, M.TRACK)  # fmt: skip


def _visible(world, camera, T, P, distortion=None, margin=8.0):
    """Pixel coordinates of world points P (N, 3) in a frame and whether each is visible (in
    the image, unoccluded)."""
    from ..camera import transform_points

    pc = transform_points(T, P)
    z = pc[:, 2]
    ok = z > 1.0
    uv = np.full((len(P), 2), np.nan)
    if distortion is None:
        uv[ok] = camera.project(pc[ok])
    else:
        import cv2

        K = camera.K.copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        pr, _ = cv2.projectPoints(
            pc[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.asarray(distortion, float)
        )
        uv[ok] = pr.reshape(-1, 2) + 0.5
    ok &= (uv[:, 0] >= margin) & (uv[:, 0] < camera.width - margin)
    ok &= (uv[:, 1] >= margin) & (uv[:, 1] < camera.height - margin)
    idx = np.flatnonzero(ok)
    if len(idx):
        C = -T[:3, :3].T @ T[:3, 3]
        d = P[idx] - C
        t, prim, _, _ = world.raycast(np.broadcast_to(C, d.shape), d, "video")
        ok[idx] = prim >= 0
        ok[idx] &= np.abs(t - 1.0) * np.linalg.norm(d, axis=1) < 0.15
    return uv, ok


def place_gcps(world, frames: list[dict], camera) -> list[dict]:
    """Choose GCP target positions on open ground seen by several frames of each area.
    ``frames``: dicts with ``area``, ``pose``. Stores them in ``world.gcps`` (so the renderer
    paints them) and returns them."""
    spec = world.preset.gcp
    gcps = []
    for ar in world.areas:
        fr = [f for f in frames if f["area"] == ar.spec.name]
        if not fr:
            continue
        rng = stream(world.seed, "gcp", ar.spec.name)
        # candidates: ground points seen through random pixels of the area's frames
        cand = []
        for f in fr[:: max(1, len(fr) // 12)]:
            T = f["pose"]
            u = rng.uniform(0.1, 0.9, 40) * camera.width
            v = rng.uniform(0.15, 0.9, 40) * camera.height
            dc = np.c_[(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(40)]
            dw = dc @ T[:3, :3]
            C = -T[:3, :3].T @ T[:3, 3]
            t, prim, _, _ = world.raycast(np.broadcast_to(C, dw.shape), dw, "video")
            ok = (prim >= 0) & (world.mesh("video").mat[np.maximum(prim, 0)] == M.TERRAIN)
            cand.append(C + dw[ok] * t[ok, None])
        cand = np.concatenate(cand) if cand else np.zeros((0, 3))
        # open ground only: nothing above the target's corners
        if len(cand):
            mats, _, _ = world.classify_ground(cand[:, 0], cand[:, 1], cand[:, 2])
            good = np.isin(mats, GCP_GROUND)
            for dx, dy in ((0, 0), (1.2, 1.2), (-1.2, 1.2), (1.2, -1.2), (-1.2, -1.2)):
                top, _ = world.dsm_height(cand[:, 0] + dx, cand[:, 1] + dy, "video")
                good &= np.abs(top - world.surface_height(cand[:, 0] + dx, cand[:, 1] + dy)) < 0.05
            cand = cand[good]
        counts = np.zeros(len(cand), np.int64)
        if len(cand):
            for f in fr:  # all candidates of a frame in one ray cast
                counts += _visible(world, camera, f["pose"], cand)[1]
        order = np.argsort(-counts + rng.uniform(0, 0.5, len(counts)), kind="stable")
        chosen = []
        for i in order:
            if counts[i] < spec.min_views or len(chosen) >= spec.per_area:
                break
            if all(np.hypot(*(cand[i, :2] - cand[j, :2])) > 18.0 for j in chosen):
                chosen.append(i)
        for i in chosen:
            x, y = cand[i, :2]
            gcps.append({"name": f"gcp_{ar.spec.name}{len([g for g in gcps if g['area'] == ar.spec.name]) + 1:02d}",
                         "area": ar.spec.name, "x": float(x), "y": float(y),
                         "z": float(world.surface_height(np.array([x]), np.array([y]))[0]),
                         "size": spec.target_size_m, "angle": float(rng.uniform(0, np.pi / 2))})  # fmt: skip
    world.gcps = gcps
    return gcps


def gcp_observations(world, frames: list[dict], camera, distortion=None) -> list[dict]:
    """Pixel observations of the GCP centres in every frame that sees them (with pixel
    noise). ``frames``: dicts with ``pose``, ``image`` (name relative to ``sequences/``),
    ``area``."""
    spec = world.preset.gcp
    rng = stream(world.seed, "gcp-obs")
    if not world.gcps:
        return []
    P = np.array([[g["x"], g["y"], g["z"]] for g in world.gcps])
    areas = np.array([g["area"] for g in world.gcps])
    seen = {}
    for fi, f in enumerate(frames):  # one ray cast per frame for all GCPs
        uv, ok = _visible(world, camera, f["pose"], P, distortion)
        for gi in np.flatnonzero(ok & (areas == f["area"])):
            seen[(gi, fi)] = uv[gi]
    obs = []
    for gi, g in enumerate(world.gcps):  # GCP-major order, like a hand-made gcp_list.txt
        for fi, f in enumerate(frames):
            if (gi, fi) in seen:
                u, v = seen[(gi, fi)] + rng.normal(0, spec.pixel_noise_px, 2)
                obs.append({"gcp": g["name"], "image": f["image"], "u": float(u), "v": float(v)})
    return obs


def write_gcp_list(world, obs: list[dict], path: Path) -> None:
    """OpenDroneMap ``gcp_list.txt``: a CRS line, then ``geo_x geo_y geo_z im_x im_y image_name
    gcp_name`` (projected CRS, unshifted; heights orthometric in the LiDAR datum)."""
    by = {g["name"]: g for g in world.gcps}
    lines = [world.preset.geo.crs]
    for o in obs:
        g = by[o["gcp"]]
        E, N = world.to_projected(g["x"], g["y"])
        lines.append(f"{float(E):.3f} {float(N):.3f} {g['z'] + world.global_shift[2]:.3f} "
                     f"{o['u']:.2f} {o['v']:.2f} {o['image']} {g['name']}")  # fmt: skip
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())


# -- flight log --------------------------------------------------------------------------------
def flight_log(world, seq, traj: dict) -> list[dict]:
    """GPS-like log of a sequence: a take-off record on the ground straight below frame 0
    (``rel_alt_m`` = 0, no image), then one record per frame. ``abs_alt_m`` is a GPS
    ellipsoidal height (WGS84) with a constant bias and noise; ``rel_alt_m`` a barometric
    height above the take-off point."""
    spec = world.preset.flightlog
    geo = world.preset.geo
    rng = stream(world.seed, "flightlog", seq.name)
    C = np.asarray(traj["centers"])
    home = np.asarray(traj["home"])
    climb = 3.0
    t_takeoff = -(traj["rel_alt"] / climb) - 5.0
    pts = np.vstack([home[None], C])
    times = np.r_[t_takeoff, traj["time_s"]]
    n = len(pts)
    walk = np.cumsum(rng.normal(0, spec.gps_walk_m, (n, 2)), axis=0)
    walk -= walk.mean(axis=0)
    xy = pts[:, :2] + walk + rng.normal(0, spec.gps_sigma_m, (n, 2))
    lon, lat = world.to_lonlat(xy[:, 0], xy[:, 1])
    bias = rng.normal(0, spec.alt_bias_sigma_m)
    abs_alt = (
        pts[:, 2]
        + world.global_shift[2]
        + geo.geoid_offset_m
        + bias
        + rng.normal(0, spec.alt_sigma_m, n)
    )
    rel = pts[:, 2] - home[2] + rng.normal(0, spec.baro_sigma_m, n)
    rel[0] = 0.0  # the barometer is zeroed at take-off
    rows = []
    for i in range(n):
        rows.append({"time_s": f"{times[i]:.3f}", "image": "" if i == 0 else f"{i - 1:06d}.png",
                     "lat": f"{lat[i]:.8f}", "lon": f"{lon[i]:.8f}", "abs_alt_m": f"{abs_alt[i]:.2f}",
                     "rel_alt_m": f"{rel[i]:.2f}"})  # fmt: skip
    return rows


def write_flight_log(rows: list[dict], path: Path) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=FLIGHTLOG_COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write_bytes(path, buf.getvalue().encode())
