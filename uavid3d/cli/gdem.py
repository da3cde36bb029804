"""Commands ``uavid3d gdem prepare|info``: parse, call :mod:`uavid3d.geo`, print the results."""

from __future__ import annotations

import json
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("gdem", help="prepare GDEM tiles for TanDepth, show their info",
                       description="GDEM pre-flight set-up: reproject, shift, datum, densify, "
                       "tile (paper 'Pre-flight Setup').")  # fmt: skip
    gs = p.add_subparsers(dest="gdem_command", metavar="SUBCOMMAND")
    _add_prepare(gs)
    pi = gs.add_parser("info", help="describe a tile store (folder or index.json) or a DEM")
    pi.add_argument("path")
    pi.add_argument("--json", action="store_true")
    pi.set_defaults(func=_cmd_info)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _density(text: str):
    import argparse

    if text == "original":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"density must be points per m^2 or 'original', got {text!r}") from None


def _add_prepare(gs) -> None:
    pp = gs.add_parser("prepare", help="DEM GeoTIFF -> densified tiles in a scene's world frame")
    pp.add_argument("dem", nargs="+", help="DEM GeoTIFF (e.g. a TanDEM-X or Copernicus tile); "
                    "several tiles, a folder of them or a GDAL .vrt are mosaicked")  # fmt: skip
    pp.add_argument("--scene", required=True, help="scene folder (scene.json, frames.csv)")
    pp.add_argument("--out", help="tile folder (default SCENE_DIR/../gdem_tiles/<scene>)")
    pp.add_argument("--density", type=_density, default=0.05,
                    help="points per m^2 (default 0.05), or 'original': the DEM's own nodes (paper Table V)")
    pp.add_argument("--seed", type=int, default=0)
    pp.add_argument("--tile-size", type=float, default=250.0, help="tile side in metres")
    pp.add_argument("--area", choices=("surface", "horizontal"), default="surface")
    pp.add_argument("--margin", type=float, default=600.0,
                    help="metres around the camera positions (default 600)")  # fmt: skip
    pp.add_argument("--bounds", type=float, nargs=4, metavar=("XMIN", "YMIN", "XMAX", "YMAX"),
                    help="area of interest in world coordinates instead of the cameras + margin")  # fmt: skip
    pp.add_argument("--dem-datum", help="vertical datum of the DEM when it does not declare it "
                    "(ellipsoidal, EGM2008, ...)")  # fmt: skip
    pp.add_argument("--vertical-offset", type=float,
                    help="metres added to DEM heights to reach the scene datum")  # fmt: skip
    pp.add_argument("--geoid-grid", help="GeoTIFF of the geoid undulation N (EPSG:4326)")
    pp.add_argument("--lidar", nargs="+", help="LAS/LAZ files to check the vertical datum with")
    pp.add_argument("--datum-tol", type=float, default=10.0,
                    help="largest accepted median DEM - reference gap in metres (default 10)")  # fmt: skip
    pp.add_argument("--overwrite", action="store_true")
    pp.set_defaults(func=_cmd_prepare)


def _cmd_prepare(a) -> int:
    from ..errors import InputError
    from ..geo.prepare import PrepareConfig, apply_stated_offset, prepare_for_scene
    from ..store import read_scene

    scene = read_scene(a.scene)
    dem = a.dem[0] if len(a.dem) == 1 else a.dem
    if a.out and Path(a.out).exists() and not Path(a.out).is_dir():
        raise InputError(f"{a.out}: --out names an existing file; the tile store is a folder")
    cfg = PrepareConfig(density=a.density, seed=a.seed, tile_size=a.tile_size, area=a.area,
                        margin_m=a.margin, datum_tol_m=a.datum_tol, dem_datum=a.dem_datum,
                        vertical_offset_m=a.vertical_offset, geoid_grid=a.geoid_grid)  # fmt: skip
    note = apply_stated_offset(scene, cfg, dem)
    if note:
        print(note)
    st = prepare_for_scene(dem, scene, cfg, out=a.out, bounds=a.bounds, lidar=a.lidar,
                           overwrite=a.overwrite)  # fmt: skip
    print(describe(st.index, st.root))
    return 0


def describe(ix: dict, root) -> str:
    """The text ``gdem prepare`` and ``gdem info`` print for a tile store's index."""
    d = ix.get("densify", {})
    v = ix.get("vertical", {})
    lines = [f"tiles      {root}",
             f"crs        {ix['crs']}  shift {ix['global_shift']}  datum {ix['vertical_datum']}",
             f"dem        {ix.get('dem', {}).get('path')}  datum "
             f"{ix.get('dem', {}).get('vertical_datum')}",
             f"vertical   {v.get('method')} {v.get('source_datum')} -> {v.get('target_datum')}"
             + (f" offset {v['offset_m']:+.3f} m" if v.get("method") == "offset" else "")
             + (f" grid {v['grid_path']}" if v.get("method") == "grid" else ""),
             f"densify    {d.get('density_pts_m2')} pts/m^2 seed {d.get('seed')} "
             f"({d.get('area')} area, {d.get('n_triangles')} triangles)",
             f"points     {ix['n_points']} in {len(ix['tiles'])} tiles of "
             f"{ix['tiling']['tile_size']} m"]  # fmt: skip
    dm = ix.get("dem", {})
    if dm.get("n_implausible") or dm.get("n_known_nodata") or len(dm.get("files", [])) > 1:
        lines.append(f"holes      {dm.get('n_nodata')} DEM nodes without a height (nodata), of them "
                     f"{dm.get('n_known_nodata', 0)} at a product's nodata value and "
                     f"{dm.get('n_implausible', 0)} outside the plausible range; never points")  # fmt: skip
    if len(dm.get("files", [])) > 1:
        lines.append(f"mosaic     {len(dm['files'])} DEM files: " + ", ".join(Path(f).name for f in dm["files"]))
    for c in ix.get("datum_checks", []):
        lines.append(f"check      {c['message']}")
    return "\n".join(lines)


def _cmd_info(a) -> int:
    p = Path(a.path)
    if p.suffix.lower() in (".tif", ".tiff", ".vrt"):
        from ..geo.dem import dem_info

        info = dem_info(p)
        if a.json:
            print(json.dumps(info, indent=2))
        else:
            for k, v in info.items():
                print(f"{k:15s} {v}")
        return 0
    from ..geo.tiles import TileStore

    st = TileStore(p)
    if a.json:
        print(json.dumps({k: v for k, v in st.index.items() if k != "tiles"}
                         | {"n_tiles": len(st)}, indent=2, default=str))  # fmt: skip
    else:
        print(describe(st.index, st.root))
    return 0
