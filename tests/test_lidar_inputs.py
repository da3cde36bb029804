"""LiDAR as states publish it (issue 15): a folder of LAZ tiles, in another CRS than the recipe's
(Gauss-Krueger EPSG:31467 vs UTM 32N), reprojected with pyproj; truncated tiles and a tile in a
disagreeing CRS found by ``recipes check`` before any stage runs.

Truth: the same build with the synthetic world's own UTM tiles (the GK tiles are those points,
projected to GK with pyproj and written at 1 mm)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import laspy
import numpy as np
import pycolmap
import pytest
from pyproj import CRS, Transformer

from uavid3d.builder.inputs import check_inputs
from uavid3d.errors import InputError
from uavid3d.geo.lidar import check_lidar_file, lidar_files, read_lidar, tiles_crs

GK = "EPSG:31467"


def read_all(world: Path):
    parts = [laspy.read(str(p)) for p in sorted((world / "lidar").iterdir())]
    xyz = np.concatenate([np.c_[las.x, las.y, las.z] for las in parts])
    cls = np.concatenate([np.asarray(las.classification) for las in parts])
    return xyz, cls


def write_tiles(folder: Path, xyz, cls, *, crs=None, n=2, fmt="laz", scale=0.001):
    """``n`` x ``n`` tiles of the points (x, y in their CRS), without a CRS VLR unless given."""
    folder.mkdir(parents=True, exist_ok=True)
    ex = np.linspace(xyz[:, 0].min(), xyz[:, 0].max() + 1e-6, n + 1)
    ey = np.linspace(xyz[:, 1].min(), xyz[:, 1].max() + 1e-6, n + 1)
    names = []
    for i in range(n):
        for j in range(n):
            sel = (xyz[:, 0] >= ex[i]) & (xyz[:, 0] < ex[i + 1]) & (xyz[:, 1] >= ey[j]) & (xyz[:, 1] < ey[j + 1])
            hdr = laspy.LasHeader(point_format=6, version="1.4")
            hdr.scales = np.array([scale] * 3)
            hdr.offsets = np.floor(xyz[sel].min(0))
            if crs is not None:
                hdr.add_crs(CRS.from_user_input(crs))
            las = laspy.LasData(hdr)
            las.x, las.y, las.z = xyz[sel, 0], xyz[sel, 1], xyz[sel, 2]
            las.classification = cls[sel]
            p = folder / f"tile_{i}_{j}.{fmt}"
            las.write(str(p))
            names.append(p)
    return names


@pytest.fixture(scope="module")
def gk_inputs(tiny_world, tmp_path_factory):
    """The tiny world's inputs with its LiDAR also as 4 GK LAZ tiles in ``lidar_gk/`` (no CRS
    VLR: declared in the recipe) and a copy in UTM in ``lidar_utm/``."""
    root = tmp_path_factory.mktemp("gk") / "inputs"
    root.mkdir()
    for name in ("sequences", "gcp_list.txt", "flightlog", "gdem", "lidar"):
        os.symlink(tiny_world / name, root / name)
    xyz, cls = read_all(tiny_world)
    t = Transformer.from_crs("EPSG:25832", GK, always_xy=True)
    gx, gy = t.transform(xyz[:, 0], xyz[:, 1])
    write_tiles(root / "lidar_gk", np.c_[gx, gy, xyz[:, 2]], cls)
    return root


def recipe_with(recipe, inputs: Path, **lidar):
    r = dataclasses.replace(recipe, georef=dataclasses.replace(
        recipe.georef, lidar=dataclasses.replace(recipe.georef.lidar, **lidar)))  # fmt: skip
    r.path, r.inputs_dir = recipe.path, inputs
    return r


def camera_centres(wd: Path, scene: str, shift) -> dict:
    import json

    rec = pycolmap.Reconstruction(str(wd / "build" / scene / "georeg" / "model"))
    g = json.loads((wd / "build" / scene / "georeg" / "georeg.json").read_text())
    s = np.asarray(g["global_shift"])
    return {im.name: np.asarray(im.projection_center()) + s for im in rec.images.values()}, g


def test_gauss_krueger_tiles_in_a_folder_georeference_like_utm(tiny_recipe, gk_inputs, tmp_path):
    """Four GK LAZ tiles in a folder, declared EPSG:31467, while the recipe works in UTM 32N:
    the same camera centres (within 1 cm) as the world's own UTM tiles."""
    from uavid3d.builder.pipeline import run_build

    utm = recipe_with(tiny_recipe, gk_inputs)
    gk = recipe_with(tiny_recipe, gk_inputs, files=["lidar_gk"], crs=GK)
    assert check_inputs(gk) == []
    # Without the declaration the tiles have no CRS: said before any stage runs.
    no_crs = recipe_with(tiny_recipe, gk_inputs, files=["lidar_gk"])
    assert any("has no CRS VLR; set 'georef.lidar.crs'" in p for p in check_inputs(no_crs))
    run_build(utm, tmp_path / "utm", until="georeg")
    run_build(gk, tmp_path / "gk", until="georeg")
    cu, gu = camera_centres(tmp_path / "utm", utm.scene, None)
    cg, gg = camera_centres(tmp_path / "gk", gk.scene, None)
    assert sorted(cu) == sorted(cg) and len(cu) >= 3
    d = np.array([np.linalg.norm(cu[k] - cg[k]) for k in cu])
    print(f"GK folder vs UTM tiles: camera centres differ by at most {d.max() * 1000:.2f} mm "
          f"(median {np.median(d) * 1000:.2f} mm) over {len(d)} cameras")
    assert d.max() < 0.01
    assert gg["global_shift"] == gu["global_shift"]  # the GK tiles' centre, taken to UTM


def test_reader_reprojects_gk_to_utm_to_the_millimetre(tiny_world, gk_inputs):
    xyz, _ = read_all(tiny_world)
    files = lidar_files(gk_inputs / "lidar_gk")
    assert [p.name for p in files] == ["tile_0_0.laz", "tile_0_1.laz", "tile_1_0.laz", "tile_1_1.laz"]
    got, _ = read_lidar(files, to_crs="EPSG:25832", las_crs=CRS.from_user_input(GK))
    from scipy.spatial import cKDTree

    d, _ = cKDTree(xyz).query(got, k=1, workers=1)
    assert len(got) == len(xyz) and d.max() < 0.002  # 1 mm tiles + the round trip


def test_dense_roof_check_reads_gk_tiles_like_georeg(tiny_world, gk_inputs):
    """The dense stage's roof check (mvs/qa.py) reads the LiDAR through the same reprojecting
    reader as georeg: the GK tiles give the UTM roof points, cropped in the world frame."""
    from scipy.spatial import cKDTree

    from uavid3d.mvs.qa import read_lidar_points

    shift = np.array([365000.0, 5786300.0, 0.0])
    box = (np.array([-150.0, -150.0, -100.0]), np.array([150.0, 150.0, 200.0]))
    want = read_lidar_points(lidar_files(tiny_world / "lidar"), shift=shift, bbox=box)
    gk = lidar_files(gk_inputs / "lidar_gk")
    assert len(read_lidar_points(gk, shift=shift, bbox=box)) == 0  # as stored: GK numbers, out of the box
    got = read_lidar_points(gk, shift=shift, bbox=box, to_crs="EPSG:25832", las_crs=GK)
    assert len(want) > 1000 and len(got) == len(want)
    assert cKDTree(want).query(got, k=1, workers=1)[0].max() < 0.002


def test_disagreeing_and_truncated_tiles_are_named(tiny_recipe, tiny_world, tmp_path):
    xyz, cls = read_all(tiny_world)
    root = tmp_path / "inputs"
    root.mkdir()
    for name in ("sequences", "gcp_list.txt", "flightlog", "gdem"):
        os.symlink(tiny_world / name, root / name)
    tiles = write_tiles(root / "lidar", xyz, cls, crs="EPSG:25832+7837", scale=0.01)
    # One tile re-written with a Gauss-Krueger CRS VLR (and its coordinates left in UTM).
    las = laspy.read(str(tiles[1]))
    las.header.vlrs.clear()
    las.header.add_crs(CRS.from_user_input(GK))
    las.write(str(tiles[1]))
    # And one truncated: the last LAZ chunk is cut.
    data = tiles[3].read_bytes()
    tiles[3].write_bytes(data[: len(data) - 500])
    r = recipe_with(tiny_recipe, root, files=["lidar"])
    problems = check_inputs(r)
    assert any(p.startswith(f"{tiles[1]}: LAS CRS is DHDN / 3-degree Gauss-Kruger zone 3") for p in problems), problems
    assert any(p.startswith(f"{tiles[3]}: not a readable LAS/LAZ file, or truncated") for p in problems), problems
    with pytest.raises(InputError, match="truncated"):
        check_lidar_file(tiles[3])
    # A UTM tile declared as GK (the case): named by recipes check, not found late.
    r2 = recipe_with(tiny_recipe, root, files=[str(tiles[0])], crs=GK)
    assert any("says DHDN / 3-degree Gauss-Kruger zone 3" in p for p in check_inputs(r2))
    with pytest.raises(InputError, match="tile_0_1.laz: LAS CRS is DHDN"):
        tiles_crs(tiles[:2])


def test_compound_crs_vertical_part_feeds_the_datum_check(tiny_recipe, tiny_world, tmp_path):
    """A compound CRS's vertical part is the LiDAR's height datum: DHHN2016 tiles for a scene
    stated in EGM2008 without an offset are refused; stated DHHN2016 for EGM2008 tiles too."""
    xyz, cls = read_all(tiny_world)
    root = tmp_path / "inputs"
    root.mkdir()
    for name in ("sequences", "gcp_list.txt", "flightlog", "gdem"):
        os.symlink(tiny_world / name, root / name)
    write_tiles(root / "lidar", xyz, cls, crs="EPSG:25832+3855", n=1, scale=0.01)  # EGM2008 heights
    r = recipe_with(tiny_recipe, root, files=["lidar"], vertical_datum=None)
    assert any("the LiDAR's heights are EGM2008 (its CRS), the scene's DHHN2016" in p for p in check_inputs(r))
    r = recipe_with(tiny_recipe, root, files=["lidar"], vertical_datum="DHHN2016")
    assert any("gives EGM2008 heights, georef.lidar.vertical_datum" in p for p in check_inputs(r))
