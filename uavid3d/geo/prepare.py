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
    product_vertical_datum,
    resolve_vertical_shift,
)
from .dem import dem_surface, read_dem
from .densify import densify, grid_triangles
from .flightlog import read_flight_log
from .lidar import read_lidar_ground
from .tiles import FORMAT_VERSION, TileStore

__all__ = ["PrepareConfig", "prepare", "prepare_scene", "prepare_for_scene", "scene_bounds",
           "scene_gdem_source", "scene_reference", "stated_vertical_offset",
           "apply_stated_offset"]  # fmt: skip

# The libraries whose versions a tile index records.
VERSION_DISTS = ("uavid3d", "rasterio", "pyproj", "numpy")


@dataclass
class PrepareConfig:
    density: float = 0.05
    seed: int = 0
    tile_size: float = 250.0
    area: str = "surface"
    margin_m: float = 600.0
    datum_tol_m: float = 10.0
    dem_datum: str | None = None
    vertical_offset_m: float | None = None
    geoid_grid: str | None = None
    extra: dict = field(default_factory=dict)


def prepare(dem_path, out, *, frame: WorldFrame, bounds_world, config: PrepareConfig | None = None,
            reference: tuple[str, np.ndarray] | None = None, overwrite: bool = False) -> TileStore:  # fmt: skip
    """DEM GeoTIFF -> tile store at ``out`` for the world frame ``frame``.

    Args:
        bounds_world: (xmin, ymin, xmax, ymax) area of interest in world coordinates.
        reference: optional (source name, (N, 3) world ground points) for the datum check; a
            mismatch raises :class:`InputError` (never passed through).
        overwrite: rebuild even when ``out`` holds a store made with the same inputs.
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
    dem_datum = cfg.dem_datum or dem.vertical_datum
    if dem_datum is None:
        raise InputError(f"{dem_path}: the DEM does not declare its vertical datum; pass "
                         f"--dem-datum (TanDEM-X: ellipsoidal, Copernicus GLO-30: EGM2008)")  # fmt: skip
    vs = resolve_vertical_shift(dem_datum, frame.datum, offset_m=cfg.vertical_offset_m,
                                geoid_grid=cfg.geoid_grid)  # fmt: skip
    surf = dem_surface(dem, frame, vs)
    valid = np.isfinite(surf.z)
    if not valid.any():
        raise InputError(f"{dem_path}: only nodata inside the area of interest")
    checks = []
    if reference is not None:
        chk = check_datum(surf, reference[1], tol_m=cfg.datum_tol_m, source=reference[0])
        checks.append(chk.record())
        if not chk.ok and chk.n >= 3:
            raise InputError(f"{dem_path}: {chk.message}")
    nodes = np.stack([surf.x, surf.y, surf.z], -1).reshape(-1, 3)
    tris = grid_triangles(valid)
    pts = densify(nodes, tris, cfg.density, seed=cfg.seed, area=cfg.area)
    meta = {"fingerprint": fingerprint,
            "dem": {"path": str(Path(dem_path).resolve()), "sha256": sha256_file(dem_path),
                    "crs_wkt": dem.crs_wkt, "window": list(dem.window), "nodata": dem.nodata,
                    "vertical_datum": normalize_datum(dem_datum),
                    "n_nodes": int(valid.sum()), "n_nodata": int((~valid).sum())},
            "vertical": vs.record(), "datum_checks": checks,
            "densify": {"density_pts_m2": cfg.density, "seed": cfg.seed, "area": cfg.area,
                        "triangulation": "grid-index", "n_triangles": int(len(tris)),
                        "n_points": int(len(pts))},
            "bounds_world": [float(v) for v in b], "versions": versions(VERSION_DISTS, runtime=False), **cfg.extra}  # fmt: skip
    return TileStore.write(out, pts, frame=frame, tile_size=cfg.tile_size, surface=surf, meta=meta)


def _fingerprint(dem_path, frame, bounds, cfg) -> str:
    d = {"dem": sha256_file(dem_path), "frame": asdict(frame), "bounds": [float(v) for v in bounds],
         "cfg": {k: v for k, v in asdict(cfg).items()}, "v": FORMAT_VERSION}  # fmt: skip
    if cfg.geoid_grid:
        d["grid"] = sha256_file(cfg.geoid_grid)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def scene_bounds(scene, margin_m: float) -> tuple[float, float, float, float]:
    C = np.array([camera_center(f.cam_from_world) for f in scene.frames])
    if len(C) == 0:
        raise InputError(f"{scene.dir}: scene has no frames; give --bounds")
    return (C[:, 0].min() - margin_m, C[:, 1].min() - margin_m, C[:, 0].max() + margin_m,
            C[:, 1].max() + margin_m)  # fmt: skip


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
        if len(files) != 1:
            raise InputError(f"{scene.dir / 'scene.json'}: {len(files)} GDEM files; mosaic them "
                             f"first (gdalbuildvrt) and name the .vrt")  # fmt: skip
        g["path"] = files[0]
    for k in ("path", "tiles", "geoid_grid"):
        if g.get(k):
            p = Path(g[k])
            g[k] = str(p if p.is_absolute() else (scene.dir / p).resolve())
    path = g.get("path")
    if path and (Path(path).is_dir() or path.endswith(".json")):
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
            if not p.exists():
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
                   reference=reference)  # fmt: skip


def _default_cache() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "uavid3d" / "gdem"



def apply_stated_offset(scene, config: PrepareConfig, dem_path) -> str | None:
    """Without an explicit offset or geoid grid in ``config``, use the offset the scene states
    (its ``sources.geoid``, explicit too): set it on ``config`` and return the line that says
    so; None when nothing was applied."""
    if config.vertical_offset_m is not None or config.geoid_grid is not None:
        return None
    dem_datum = config.dem_datum or product_vertical_datum(dem_path)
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
    ref = ("lidar", read_lidar_ground(lidar, frame)) if lidar else scene_reference(scene, frame)
    out = Path(out) if out else scene.dir.parent / "gdem_tiles" / scene.scene_id
    return prepare(dem_path, out, frame=frame, bounds_world=bounds, config=config, reference=ref,
                   overwrite=overwrite)  # fmt: skip
