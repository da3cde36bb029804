"""GDEM pre-flight set-up of TanDepth (paper, "Pre-flight Setup"): a DEM GeoTIFF prepared into a
tile store in a scene's world frame::

    GeoTIFF --rasterio, windowed to the AOI, nodata -> NaN--> DemGrid (source CRS, source datum)
      --pyproj always_xy--> scene projected CRS, minus the global shift  (horizontal)
      --VerticalShift--> scene vertical datum: none | offset | geoid grid | pyproj (no ballpark)
      --check_datum--> compare with LiDAR ground / flight log; a tens-of-metres gap is an error
      --grid_triangles + densify--> triangles in grid-index space, area-weighted seeded samples
      --TileStore.write--> OUT/tiles/r{row}_c{col}.npz + OUT/grid.npz + OUT/index.json (last)
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..camera import camera_center
from ..errors import InputError
from ..store import sha256_file
from ..versions import versions
from .crs import WorldFrame, transformer
from .datums import (
    check_datum,
    is_ellipsoidal,
    normalize_datum,
    resolve_vertical_shift,
)
from .dem import dem_files, dem_surface, dem_vertical_datum, read_dem
from .densify import densify, grid_triangles
from .flightlog import is_srt, read_flight_log
from .lidar import check_lidar_file, lidar_files, read_lidar_ground
from .tiles import FORMAT_VERSION, TileStore

__all__ = ["PrepareConfig", "ORIGINAL", "prepare", "prepare_scene", "prepare_for_scene", "scene_bounds",
           "scene_view_xy", "check_coverage",
           "scene_gdem_source", "scene_reference", "stated_vertical_offset",
           "apply_stated_offset"]  # fmt: skip

log = logging.getLogger(__name__)
# PrepareConfig fields that decide only whether inputs are accepted, not the tiles: left out of
# the fingerprint (the cache key of a prepared store).
_CHECK_ONLY = ("datum_min_points", "max_uncovered")

# The libraries whose versions a tile index records.
VERSION_DISTS = ("uavid3d", "rasterio", "pyproj", "numpy")
# PrepareConfig.density that keeps the DEM's own grid nodes, not densified (the paper's Table V
# "Original" row: TanDEM-X at its 30 m spacing).
ORIGINAL = "original"


@dataclass
class PrepareConfig:
    density: float | str = 0.05  # points per m^2, or ORIGINAL: the DEM's nodes as they are
    seed: int = 0
    tile_size: float = 250.0
    area: str = "surface"
    margin_m: float = 600.0
    datum_tol_m: float = 10.0
    datum_min_points: int = 3  # fewer reference points inside the DEM: the datum is not checked
    max_uncovered: float = 0.02  # largest share of the cameras' view outside the DEM
    dem_datum: str | None = None
    vertical_offset_m: float | None = None
    geoid_grid: str | None = None
    extra: dict = field(default_factory=dict)


def prepare(dem_path, out, *, frame: WorldFrame, bounds_world, config: PrepareConfig | None = None,
            reference: tuple[str, np.ndarray] | None = None, overwrite: bool = False,
            view=None) -> TileStore:  # fmt: skip
    """DEM raster(s) -> tile store at ``out`` for the world frame ``frame``. ``dem_path``: a
    GeoTIFF, a GDAL VRT, a folder of them or a list (mosaicked on their common grid).

    Args:
        bounds_world: (xmin, ymin, xmax, ymax) area of interest in world coordinates.
        reference: optional (source name, (N, 3) world ground points) for the datum check; a
            mismatch raises :class:`InputError` (never passed through).
        overwrite: rebuild even when ``out`` holds a store made with the same inputs.
        view: (N, 2) world xy the cameras see (:func:`scene_view_xy`); more than
            ``config.max_uncovered`` of them outside the DEM is an :class:`InputError` naming
            the uncovered part (:func:`check_coverage`).
    """
    cfg = config or PrepareConfig()
    out = Path(out)
    fingerprint = _fingerprint(dem_path, frame, bounds_world, cfg)
    if not overwrite and (out / "index.json").exists():
        try:
            old = TileStore(out)
            if old.index.get("fingerprint") == fingerprint:
                return old
        except InputError:
            pass
    b = np.asarray(bounds_world, np.float64)
    proj_bounds = (b[0] + frame.shift[0], b[1] + frame.shift[1], b[2] + frame.shift[0],
                   b[3] + frame.shift[1])  # fmt: skip
    dem = read_dem(dem_path, bounds=proj_bounds, bounds_crs=frame.crs)
    where = dem.path
    dem_datum = cfg.dem_datum or dem.vertical_datum
    if dem_datum is None:
        raise InputError(f"{where}: the DEM does not declare its vertical datum; pass "
                         f"--dem-datum (TanDEM-X: ellipsoidal, Copernicus GLO-30: EGM2008)")  # fmt: skip
    vs = resolve_vertical_shift(dem_datum, frame.datum, offset_m=cfg.vertical_offset_m,
                                geoid_grid=cfg.geoid_grid)  # fmt: skip
    surf = dem_surface(dem, frame, vs)
    valid = np.isfinite(surf.z)
    if not valid.any():
        raise InputError(f"{where}: only nodata inside the area of interest")
    if view is not None:
        check_coverage(surf, view, b, where=where, max_uncovered=cfg.max_uncovered)
    checks = []
    if reference is not None:
        chk = check_datum(surf, reference[1], tol_m=cfg.datum_tol_m, source=reference[0],
                          min_points=cfg.datum_min_points)  # fmt: skip
        checks.append(chk.record())
        if not chk.ok and chk.n >= cfg.datum_min_points:
            raise InputError(f"{where}: {chk.message}")
        if not chk.ok:
            log.warning("%s: %s", where, chk.message)
    nodes = np.stack([surf.x, surf.y, surf.z], -1).reshape(-1, 3)
    tris = grid_triangles(valid)
    if cfg.density == ORIGINAL:
        pts = nodes[valid.ravel()]
    else:
        pts = densify(nodes, tris, cfg.density, seed=cfg.seed, area=cfg.area)
    meta = {"fingerprint": fingerprint,
            "dem": {**_dem_record(dem_path, dem), "crs_wkt": dem.crs_wkt, "window": list(dem.window),
                    "nodata": dem.nodata, "vertical_datum": normalize_datum(dem_datum),
                    "n_nodes": int(valid.sum()), "n_nodata": int((~valid).sum()),
                    "n_known_nodata": dem.n_known_nodata, "n_implausible": dem.n_implausible,
                    "raster_type": dem.raster_type},
            "vertical": vs.record(), "datum_checks": checks,
            "densify": {"density_pts_m2": cfg.density, "seed": cfg.seed, "area": cfg.area,
                        "triangulation": "grid-index", "n_triangles": int(len(tris)),
                        "n_points": int(len(pts))},
            "bounds_world": [float(v) for v in b], "versions": versions(VERSION_DISTS, runtime=False), **cfg.extra}  # fmt: skip
    return TileStore.write(out, pts, frame=frame, tile_size=cfg.tile_size, surface=surf, meta=meta)


def _dem_digest(dem_path):
    """sha256 of the DEM: one GeoTIFF's (as before there were mosaics), else [name, sha256] of
    every file GDAL reads (a VRT and its tiles, the files of a folder)."""
    files = dem_files(dem_path)
    if len(files) == 1 and files[0].suffix.lower() != ".vrt":
        return sha256_file(files[0])
    srcs = read_dem(files, bounds=None).sources if any(f.suffix.lower() == ".vrt" for f in files) \
        else [str(f.resolve()) for f in files]  # fmt: skip
    return [[Path(f).name, sha256_file(f)] for f in srcs]


def _dem_record(dem_path, dem) -> dict:
    files = dem_files(dem_path)
    if len(files) == 1 and files[0].suffix.lower() != ".vrt":
        return {"path": str(files[0].resolve()), "sha256": sha256_file(files[0])}
    return {"path": dem.path, "files": [str(f.resolve()) for f in files], "sha256": _dem_digest(dem_path)}


def _fingerprint(dem_path, frame, bounds, cfg) -> str:
    d = {"dem": _dem_digest(dem_path), "frame": asdict(frame), "bounds": [float(v) for v in bounds],
         "cfg": {k: v for k, v in asdict(cfg).items() if k not in _CHECK_ONLY}, "v": FORMAT_VERSION}  # fmt: skip
    if cfg.geoid_grid:
        d["grid"] = sha256_file(cfg.geoid_grid)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def scene_bounds(scene, margin_m: float) -> tuple[float, float, float, float]:
    C = np.array([camera_center(f.cam_from_world) for f in scene.frames])
    if len(C) == 0:
        raise InputError(f"{scene.dir}: scene has no frames; give --bounds")
    return (C[:, 0].min() - margin_m, C[:, 1].min() - margin_m, C[:, 0].max() + margin_m,
            C[:, 1].max() + margin_m)  # fmt: skip


def scene_view_xy(scene, *, grid: int = 5) -> np.ndarray:
    """World xy of what the scene's cameras see: per frame the rays through ``grid`` x ``grid``
    pixels, cut at the ground below the camera (camera z - ``agl_m``) and at the far end of the
    scene's depth range, plus the camera centres. (N, 2)."""
    far = float(scene.meta.depth_range[1])
    out = []
    for f in scene.frames:
        cam, T = f.camera, np.asarray(f.cam_from_world, np.float64)
        C = camera_center(T)
        uu, vv = np.meshgrid((np.arange(grid) + 0.5) / grid * cam.width,
                             (np.arange(grid) + 0.5) / grid * cam.height)  # fmt: skip
        d = np.stack([(uu.ravel() - cam.cx) / cam.fx, (vv.ravel() - cam.cy) / cam.fy,
                      np.ones(grid * grid)], -1) @ T[:3, :3]  # world rays, unit z-depth  # fmt: skip
        s = np.full(len(d), far)
        if np.isfinite(f.agl_m):
            with np.errstate(divide="ignore", invalid="ignore"):
                hit = -float(f.agl_m) / d[:, 2]
            s = np.where((d[:, 2] < 0) & (hit > 0), np.minimum(hit, far), far)
        out += [C[None, :2], (C + s[:, None] * d)[:, :2]]
    return np.concatenate(out) if out else np.zeros((0, 2))


_SIDES = ("north", "north-east", "east", "south-east", "south", "south-west", "west", "north-west")


def check_coverage(surface, view_xy, bounds_world, *, where: str, max_uncovered: float = 0.02) -> float:
    """The share of the view points (inside ``bounds_world``) outside the DEM's extent; more than
    ``max_uncovered`` is an :class:`InputError` naming the uncovered part (its world and lon/lat
    box and where in the view it lies). View points in the DEM's holes are logged (a warning
    with their share): the holes stay holes."""
    v = np.asarray(view_xy, np.float64).reshape(-1, 2)
    b = bounds_world
    v = v[(v[:, 0] >= b[0]) & (v[:, 0] <= b[2]) & (v[:, 1] >= b[1]) & (v[:, 1] <= b[3])]
    if not len(v):
        return 0.0
    r, c = surface._rc(v[:, 0], v[:, 1])
    H, W = surface.z.shape
    out = (r < 0) | (c < 0) | (r > H - 1) | (c > W - 1) | ~np.isfinite(r)
    holes = ~out & ~np.isfinite(surface.height(v[:, 0], v[:, 1]))
    if holes.mean() > max_uncovered:
        log.warning("%s: %.0f%% of the cameras' view area falls in DEM holes (nodata); no ground "
                    "there", where, 100 * holes.mean())  # fmt: skip
    frac = float(out.mean())
    if frac <= max_uncovered:
        return frac
    u = v[out]
    lo, hi = u.min(0), u.max(0)
    d = u.mean(0) - v.mean(0)
    span = max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1.0)
    side = "the whole view" if np.hypot(*d) < 0.1 * span else \
        f"the {_SIDES[int(np.round(np.degrees(np.arctan2(d[0], d[1])) / 45)) % 8]} of the view"  # fmt: skip
    fr = surface.frame
    lon, lat = transformer(fr.crs, "EPSG:4326").transform(np.array([lo[0], hi[0]]) + fr.shift[0],
                                                          np.array([lo[1], hi[1]]) + fr.shift[1])  # fmt: skip
    raise InputError(f"{where}: the DEM does not cover {frac:.0%} of the cameras' view area: nothing "
                     f"over world x {lo[0]:.0f}..{hi[0]:.0f} m, y {lo[1]:.0f}..{hi[1]:.0f} m (lon "
                     f"{min(lon):.5f}..{max(lon):.5f}, lat {min(lat):.5f}..{max(lat):.5f}), {side}")  # fmt: skip


def scene_gdem_source(scene) -> dict:
    """The GDEM entry of a scene's ``scene.json`` ``sources``, normalised to a dict with
    ``tiles`` (a prepared store) or ``path`` (one GeoTIFF), paths resolved against the scene
    folder, ``vertical_datum`` of the DEM and, where the scene states it, the explicit
    ``vertical_offset_m``: either given on the entry, or derived from ``sources.geoid.offset_m``
    (N, with ``h_ellipsoidal = H + N``) when exactly one of DEM and scene is ellipsoidal.

    Accepted forms: ``"gdem": "dem.tif"``, ``{"path": ...}``, ``{"files": [...]}``,
    ``{"tiles": "prepared/"}`` (also under the keys ``dem`` / ``gdem_tiles``)."""
    src = scene.meta.sources or {}
    g = None
    for key in ("gdem", "dem", "gdem_tiles"):
        if key in src:
            g = src[key]
            break
    if g is None:
        raise InputError(f"{scene.dir / 'scene.json'}: sources has no 'gdem' entry; TanDepth "
                         f"needs the scene's GDEM (GeoTIFF or prepared tiles)")  # fmt: skip
    g = {"path": g} if isinstance(g, str) else dict(g)
    if "files" in g and "path" not in g:
        files = g.pop("files")
        files = [files] if isinstance(files, str) else list(files)
        if not files:
            raise InputError(f"{scene.dir / 'scene.json'}: sources.gdem.files is empty")
        g["path"] = files[0] if len(files) == 1 else files  # several: mosaicked by read_dem
    for k in ("path", "tiles", "geoid_grid"):
        if isinstance(g.get(k), list):
            g[k] = [str(Path(v) if Path(v).is_absolute() else (scene.dir / v).resolve()) for v in g[k]]
        elif g.get(k):
            p = Path(g[k])
            g[k] = str(p if p.is_absolute() else (scene.dir / p).resolve())
    path = g.get("path")
    if isinstance(path, str) and (Path(path).is_dir() or path.endswith(".json")):
        g["tiles"] = g.pop("path")
    if g.get("vertical_offset_m") is None and g.get("vertical_datum"):
        off, note = stated_vertical_offset(scene, g["vertical_datum"])
        if off is not None:
            g["vertical_offset_m"], g["vertical_offset_from"] = off, note
    return g


def stated_vertical_offset(scene, dem_datum) -> tuple[float | None, str | None]:
    """The DEM -> scene offset that the scene itself states: ``sources.geoid.offset_m`` is the
    undulation N (``h_ellipsoidal = H + N``), usable when exactly one of the DEM's and the
    scene's datums is ellipsoidal (-N or +N). (None, None) otherwise."""
    geoid = (scene.meta.sources or {}).get("geoid")
    if not isinstance(geoid, dict) or geoid.get("offset_m") is None or dem_datum is None:
        return None, None
    dem_e = is_ellipsoidal(dem_datum)
    if dem_e == is_ellipsoidal(scene.meta.vertical_datum):
        return None, None
    n = float(geoid["offset_m"])
    return (-n if dem_e else n), f"sources.geoid.offset_m = {n} ({geoid.get('definition', '')})"


def _lidar_paths(entry, base: Path) -> list[Path]:
    if isinstance(entry, dict):
        entry = entry.get("files") or entry.get("paths") or entry.get("path")
    items = entry if isinstance(entry, (list, tuple)) else [entry]
    out = []
    for it in items:
        p = Path(it)
        p = p if p.is_absolute() else base / p
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in (".las", ".laz"))
        elif p.exists():
            out.append(p)
    return out


def scene_reference(scene, frame: WorldFrame) -> tuple[str, np.ndarray] | None:
    """Reference ground heights of a scene for the datum check, the first available of: LiDAR
    ground points (``sources.lidar``), the take-off points of the flight logs
    (``sources.flightlog``, GPS height taken to the scene datum with ``sources.geoid``), the
    ground below each camera from ``frames.csv`` (camera z minus ``agl_m``). None if none."""
    src = scene.meta.sources or {}
    if src.get("lidar"):
        paths = _lidar_paths(src["lidar"], scene.dir)
        if paths:
            crs = src["lidar"].get("crs") if isinstance(src["lidar"], dict) else None
            from pyproj import CRS

            return ("lidar", read_lidar_ground(paths, frame, max_points=50_000,
                                               las_crs=CRS.from_user_input(crs) if crs else None))  # fmt: skip
    # Flight logs: GPS (ellipsoidal) height of the take-off point, which is on the ground, taken
    # to the scene datum with the scene's stated geoid offset.
    fl, geoid = src.get("flightlog"), src.get("geoid")
    if isinstance(fl, dict) and isinstance(geoid, dict) and geoid.get("offset_m") is not None \
            and not is_ellipsoidal(frame.datum):  # fmt: skip
        files = fl.get("files", {})
        files = files.values() if isinstance(files, dict) else files
        ref = []
        for rel in files:
            p = Path(rel) if Path(rel).is_absolute() else scene.dir / rel
            if not p.exists() or is_srt(p):  # a video's telemetry starts in the air: no take-off
                continue
            log = read_flight_log(p)
            if "alt" not in log or not bool(log["geographic"]):
                continue
            X, Y = transformer("EPSG:4326", frame.crs).transform(log["lon"][0], log["lat"][0])
            ref.append([X - frame.shift[0], Y - frame.shift[1],
                        log["alt"][0] - float(geoid["offset_m"]) - frame.shift[2]])  # fmt: skip
        if ref:
            return ("flight log take-off (GPS height - geoid offset)", np.array(ref))
    ref = []
    for f in scene.frames:
        if np.isfinite(f.agl_m):
            C = camera_center(f.cam_from_world)
            ref.append([C[0], C[1], C[2] - f.agl_m])
    return ("frames (camera z - agl_m)", np.array(ref)) if ref else None


def prepare_scene(scene, *, cache_dir=None, config: PrepareConfig | None = None,
                  out=None, reference="auto") -> TileStore:  # fmt: skip
    """The GDEM tile store of a published scene: its prepared tiles when ``sources`` names them,
    else its GeoTIFF prepared on first use and cached under ``cache_dir`` (keyed by the DEM's
    checksum and every parameter, so a changed input is never served stale). ``reference``:
    "auto" checks the vertical datum against :func:`scene_reference`; None skips the check;
    or a (name, points) pair."""
    g = scene_gdem_source(scene)
    if g.get("tiles"):
        return TileStore(g["tiles"])
    cfg = config or PrepareConfig()
    cfg = PrepareConfig(**{**asdict(cfg),
                           "dem_datum": cfg.dem_datum or g.get("vertical_datum"),
                           "vertical_offset_m": cfg.vertical_offset_m
                           if cfg.vertical_offset_m is not None else g.get("vertical_offset_m"),
                           "geoid_grid": cfg.geoid_grid or g.get("geoid_grid"),
                           "extra": {**cfg.extra, "scene": scene.scene_id,
                                     "vertical_offset_from": g.get("vertical_offset_from")}})  # fmt: skip
    frame = WorldFrame.from_meta(scene.meta)
    bounds = scene_bounds(scene, cfg.margin_m)
    if isinstance(reference, str) and reference == "auto":
        reference = scene_reference(scene, frame)
    if out is None:
        base = Path(cache_dir) if cache_dir else _default_cache()
        out = base / f"{scene.scene_id}-{_fingerprint(g['path'], frame, bounds, cfg)}"
    return prepare(g["path"], out, frame=frame, bounds_world=bounds, config=cfg,
                   reference=reference, view=scene_view_xy(scene))  # fmt: skip


def _default_cache() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "uavid3d" / "gdem"



def apply_stated_offset(scene, config: PrepareConfig, dem_path) -> str | None:
    """Without an explicit offset or geoid grid in ``config``, use the offset the scene states
    (its ``sources.geoid``, explicit too): set it on ``config`` and return the line that says
    so; None when nothing was applied."""
    if config.vertical_offset_m is not None or config.geoid_grid is not None:
        return None
    dem_datum = config.dem_datum or dem_vertical_datum(dem_path)
    off, note = stated_vertical_offset(scene, dem_datum)
    if off is None:
        return None
    config.vertical_offset_m = off
    config.extra["vertical_offset_from"] = note
    return f"vertical offset {off:+.3f} m from the scene's {note}"


def prepare_for_scene(dem_path, scene, config: PrepareConfig, *, out=None, bounds=None,
                      lidar=None, overwrite: bool = False) -> TileStore:  # fmt: skip
    """``uavid3d gdem prepare``: the DEM prepared in ``scene``'s world frame over ``bounds``
    (default the cameras plus ``config.margin_m``), its datum checked against the ``lidar``
    files' ground or else :func:`scene_reference`; ``out`` defaults to
    ``SCENE_DIR/../gdem_tiles/<scene>``."""
    frame = WorldFrame.from_meta(scene.meta)
    bounds = tuple(bounds) if bounds else scene_bounds(scene, config.margin_m)
    if lidar:
        for p in lidar_files(lidar):
            check_lidar_file(p)
    ref = ("lidar", read_lidar_ground(lidar, frame)) if lidar else scene_reference(scene, frame)
    out = Path(out) if out else scene.dir.parent / "gdem_tiles" / scene.scene_id
    return prepare(dem_path, out, frame=frame, bounds_world=bounds, config=config, reference=ref,
                   overwrite=overwrite, view=scene_view_xy(scene))  # fmt: skip
