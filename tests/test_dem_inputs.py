"""DEMs as users have them (issue 15): tiles across a 1 degree boundary (several files, a folder,
a GDAL VRT), PixelIsPoint vs PixelIsArea, files without a nodata tag holding -32767 holes,
implausible heights, coverage of the cameras' view and the datum check's point count.

Truth is independent of the code: closed-form terrain in lon/lat evaluated at the points' own
coordinates (inverse-projected with pyproj), the same heights written as one file, and the
GeoTIFF tie points read raw (``GTIFF_POINT_GEO_IGNORE``)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin
from test_gdem import ARC, LAT0, LON0, to_lonlat, world_frame, write_tif

from uavid3d.camera import Camera, look_at
from uavid3d.cli import main
from uavid3d.errors import InputError
from uavid3d.geo.dem import read_dem
from uavid3d.geo.prepare import PrepareConfig, prepare
from uavid3d.store import FrameRecord, SceneMeta, SceneWriter

DLON = 1.5 * ARC  # TanDEM-X / Copernicus above 50 deg N: 1" x 1.5"


def hills(lon, lat):
    """Steep enough that half a pixel (15 m) moves heights by metres."""
    return 120.0 + (lon - LON0) * 9000.0 + (lat - LAT0) * 15000.0 + 8.0 * np.sin((lon - LON0) * 900)


def posts(lon0, lat_top, H, W, f=hills):
    """Heights at PixelIsPoint posts lon0 + j * DLON, lat_top - i * ARC, and the GDAL (corner)
    transform of such a raster."""
    lon = lon0 + DLON * np.arange(W)
    lat = lat_top - ARC * np.arange(H)
    z = f(lon[None, :], lat[:, None])
    return z, from_origin(lon0 - DLON / 2, lat_top + ARC / 2, DLON, ARC)


def write_point_tif(path, z, tr, *, nodata=-32767.0):
    write_tif(path, z, tr, nodata=nodata, tags={"VERTICAL_DATUM": "ellipsoidal", "AREA_OR_POINT": "Point"})
    return path


def frame_ell():
    return world_frame("ellipsoidal")


def tile_points(store):
    return store.all_points().astype(np.float64)


# -- several files ------------------------------------------------------------------------------
def test_two_tiles_across_a_degree_boundary_mosaic_without_seam(tmp_path):
    """Two TanDEM-X-like tiles meeting at 7 deg E (both hold the posts on the boundary) give the
    very points of the same heights written as one file: as a list, a folder and a VRT."""
    H, W, split = 50, 81, 40  # column 40 sits on lon 7.0 exactly
    lon0 = LON0 - split * DLON
    z, tr = posts(lon0, LAT0 + 0.012, H, W)
    one = write_point_tif(tmp_path / "one.tif", z, tr)
    (tmp_path / "tiles").mkdir()
    west = write_point_tif(tmp_path / "tiles/TDM1_EDEM_10_N52E006_EDEM_W84.tif", z[:, : split + 1], tr)
    tr_e = from_origin(LON0 - DLON / 2, LAT0 + 0.012 + ARC / 2, DLON, ARC)
    east = write_point_tif(tmp_path / "tiles/TDM1_EDEM_10_N52E007_EDEM_W84.tif", z[:, split:], tr_e)
    vrt = tmp_path / "mosaic.vrt"
    vrt.write_text(_vrt(tr, H, W, [(west, 0, split + 1), (east, split, W - split)]))
    from pyproj import Transformer

    from uavid3d.geo.tiles import WorldFrame

    cx, cy = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True).transform(LON0, LAT0 + 0.006)
    fr = WorldFrame("EPSG:32632", (round(cx), round(cy), 0.0), "ellipsoidal")
    bounds = (-600.0, -300.0, 600.0, 300.0)  # straddles the boundary (world x ~ 0 is 7 deg E)
    cfg = PrepareConfig(density=0.02)
    ref = prepare(one, tmp_path / "t1", frame=fr, bounds_world=bounds, config=cfg)
    for name, src in (("list", [west, east]), ("folder", tmp_path / "tiles"), ("vrt", vrt)):
        st = prepare(src, tmp_path / f"t_{name}", frame=fr, bounds_world=bounds, config=cfg)
        assert np.array_equal(tile_points(st), tile_points(ref)), name
        assert st.index["densify"]["n_triangles"] == ref.index["densify"]["n_triangles"]
    # No seam: every cell of the window is triangulated, and the points sit on the terrain.
    r, c = ref.index["dem"]["window"][2:]
    assert ref.index["densify"]["n_triangles"] == 2 * (r - 1) * (c - 1)
    P = tile_points(ref)
    lon, lat = to_lonlat(fr, P)
    lon = np.asarray(lon)
    assert lon.min() < LON0 - 0.003 and lon.max() > LON0 + 0.003
    near = np.abs(lon - LON0) < DLON
    share = near.mean() / (2 * DLON / np.ptp(lon))
    assert 0.85 < share < 1.15  # the points within one post of the boundary: the average density


def _vrt(tr, H, W, parts) -> str:
    from pyproj import CRS

    srcs = "".join(
        f'<SimpleSource><SourceFilename relativeToVRT="0">{p}</SourceFilename><SourceBand>1</SourceBand>'
        f'<SrcRect xOff="0" yOff="0" xSize="{w}" ySize="{H}"/><DstRect xOff="{x0}" yOff="0" xSize="{w}" '
        f'ySize="{H}"/></SimpleSource>'
        for p, x0, w in parts
    )
    return (f'<VRTDataset rasterXSize="{W}" rasterYSize="{H}"><SRS>{CRS.from_epsg(4326).to_wkt()}</SRS>'
            f"<GeoTransform>{tr.c!r}, {tr.a!r}, 0.0, {tr.f!r}, 0.0, {tr.e!r}</GeoTransform>"
            '<Metadata><MDI key="AREA_OR_POINT">Point</MDI><MDI key="VERTICAL_DATUM">ellipsoidal</MDI></Metadata>'
            f'<VRTRasterBand dataType="Float32" band="1"><NoDataValue>-32767</NoDataValue>{srcs}'
            "</VRTRasterBand></VRTDataset>")  # fmt: skip


def test_tiles_on_different_grids_are_named(tmp_path):
    z, tr = posts(LON0, LAT0 + 0.01, 20, 20)
    a = write_point_tif(tmp_path / "a.tif", z, tr)
    b = write_point_tif(tmp_path / "b.tif", z, from_origin(tr.c + 0.3 * DLON + 19 * DLON, tr.f, DLON, ARC))
    c = tmp_path / "c.tif"
    write_tif(c, z, from_origin(tr.c + 19 * DLON, tr.f, ARC, ARC), tags={"VERTICAL_DATUM": "ellipsoidal"})
    with pytest.raises(InputError, match=r"b\.tif: its pixels are not aligned"):
        read_dem([a, b])
    with pytest.raises(InputError, match=r"c\.tif: pixel size"):
        read_dem([a, c])


# -- raster type --------------------------------------------------------------------------------
def test_pixel_is_point_and_area_differ_by_half_a_pixel_not_more(tmp_path):
    """The same heights and the same tie point, once PixelIsArea and once PixelIsPoint: the
    prepared points follow the terrain shifted by exactly half a pixel, and nothing else."""
    H, W = 60, 80
    lon_c = LON0 + DLON * (np.arange(W) + 0.5)  # PixelIsArea: the tie point is a pixel corner
    lat_c = LAT0 + H * ARC - ARC * (np.arange(H) + 0.5)
    z = tilted(lon_c[None, :], lat_c[:, None])
    tr = from_origin(LON0, LAT0 + H * ARC, DLON, ARC)
    area = tmp_path / "area.tif"
    write_tif(area, z, tr, tags={"VERTICAL_DATUM": "ellipsoidal", "AREA_OR_POINT": "Area"})
    # GDAL writes a PixelIsPoint tie point at the centre of the first pixel: this one lands on
    # the very numbers of area.tif.
    point = write_point_tif(tmp_path / "point.tif", z, from_origin(LON0 - DLON / 2, LAT0 + H * ARC + ARC / 2, DLON, ARC))
    with rasterio.Env(GTIFF_POINT_GEO_IGNORE=True):
        with rasterio.open(area) as a, rasterio.open(point) as p:
            assert a.transform == p.transform  # the raw tags agree ...
    with rasterio.open(point) as p:
        assert p.tags()["AREA_OR_POINT"] == "Point"  # ... but the raster type does not
    fr, bounds = frame_ell(), (-900.0, -700.0, 900.0, 700.0)
    cfg = PrepareConfig(density=0.02)
    st_a = prepare(area, tmp_path / "ta", frame=fr, bounds_world=bounds, config=cfg)
    st_p = prepare(point, tmp_path / "tp", frame=fr, bounds_world=bounds, config=cfg)
    assert st_a.index["dem"]["raster_type"] == ["Area"] and st_p.index["dem"]["raster_type"] == ["Point"]
    Pa, Pp = tile_points(st_a), tile_points(st_p)
    lon_a, lat_a = (np.asarray(v) for v in to_lonlat(fr, Pa))
    lon_p, lat_p = (np.asarray(v) for v in to_lonlat(fr, Pp))
    assert np.abs(Pa[:, 2] - tilted(lon_a, lat_a)).max() < 0.02
    # point.tif's post (i, j) is area.tif's pixel (i, j) moved to its corner: the surface is
    # area.tif's moved half a pixel (14.3 m) west and half a pixel (15.4 m) north.
    assert np.abs(Pp[:, 2] - tilted(lon_p + DLON / 2, lat_p - ARC / 2)).max() < 0.02
    half = 20000.0 * (DLON / 2 + ARC / 2)  # 6.94 m: the tilt over that half pixel
    assert np.abs(Pp[:, 2] - tilted(lon_p, lat_p) - half).max() < 0.02


def tilted(lon, lat):
    """A plane in lon/lat rising 5.6 m per pixel east and 5.6 m per pixel south."""
    return 100.0 + (lon - LON0) * 20000.0 - (lat - LAT0) * 20000.0


# -- holes --------------------------------------------------------------------------------------
def test_dem_without_nodata_tag_holes_and_implausible_heights(tmp_path, caplog):
    H, W = 60, 80
    z, tr = posts(LON0, LAT0 + H * ARC, H, W)
    z[20:26, 30:38] = -32767.0  # TanDEM-X void, no nodata tag
    z[40, 10] = 12000.0  # a spike
    z[5, 60] = -900.0  # a pit below any land
    p = tmp_path / "TDM1_EDEM_10_N52E007_EDEM_W84.tif"
    write_tif(p, z, tr, nodata=None, tags={"VERTICAL_DATUM": "ellipsoidal", "AREA_OR_POINT": "Point"})
    fr = frame_ell()
    with caplog.at_level(logging.WARNING, logger="uavid3d"):
        st = prepare(p, tmp_path / "t", frame=fr, bounds_world=(-2000, -2000, 2000, 2000),
                     config=PrepareConfig(density=0.02))  # fmt: skip
    d = st.index["dem"]
    assert d["nodata"] is None and d["n_known_nodata"] == 48 and d["n_implausible"] == 2
    assert d["n_nodata"] == 50
    assert "48 cells at a known nodata value" in caplog.text
    assert "2 heights outside the plausible range -500..9000 m" in caplog.text
    P = tile_points(st)
    good = z[(z > -500) & (z < 9000)]
    assert good.min() - 1 < P[:, 2].min() and P[:, 2].max() < good.max() + 1  # no hole value
    # Holes never become points: a triangle never has a hole post as a corner, so every point
    # is at least one post (L1, in post indices) away from each hole post.
    lon, lat = (np.asarray(v) for v in to_lonlat(fr, P))
    j, i = (lon - LON0) / DLON, (LAT0 + H * ARC - lat) / ARC
    void = np.maximum(0, np.maximum(20 - i, i - 25)) + np.maximum(0, np.maximum(30 - j, j - 37))
    assert void.min() > 0.98
    assert (np.abs(i - 40) + np.abs(j - 10)).min() > 0.98 and (np.abs(i - 5) + np.abs(j - 60)).min() > 0.98
    err = np.abs(P[:, 2] - hills(lon, lat))
    assert err.max() < 0.35


# -- coverage and the datum check, through `uavid3d gdem prepare` -------------------------------
def make_scene(root, fr, xs=(-120.0, 0.0, 120.0), agl=100.0):
    """Three cameras 100 m above the terrain at world y = 0, pitched 45 deg north."""
    from pyproj import Transformer

    t = Transformer.from_crs(fr.crs, "EPSG:4326", always_xy=True)
    cam = Camera.from_fov(72.0, 128, 64)
    meta = SceneMeta("hills", fr.crs, fr.shift, fr.datum, image_size=(64, 128))
    with SceneWriter(root, meta) as w:
        for k, x in enumerate(xs):
            lon, lat = t.transform(x + fr.shift[0], fr.shift[1])
            g = float(hills(lon, lat))
            C = np.array([x, 0.0, g + agl])
            T = look_at(C, C + [0.0, 100.0, -100.0])
            w.add_frame(FrameRecord(f"s_{k:06d}", "s", k, "sparse", cam, T, agl), None, None)
    return root / "hills"


def run(argv, capsys):
    rc = main(argv)
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    return rc, out.out, out.err


def test_gdem_prepare_counts_holes_and_checks_the_datum(tmp_path, capsys):
    H, W = 60, 80
    z, tr = posts(LON0, LAT0 + H * ARC, H, W)
    z[20:26, 30:38] = -32767.0
    p = tmp_path / "dem.tif"
    write_tif(p, z, tr, nodata=None, tags={"VERTICAL_DATUM": "ellipsoidal", "AREA_OR_POINT": "Point"})
    scene = make_scene(tmp_path / "ds", frame_ell())
    rc, out, err = run(["gdem", "prepare", str(p), "--scene", str(scene), "--out", str(tmp_path / "t"),
                        "--density", "0.02", "--margin", "300"], capsys)  # fmt: skip
    assert rc == 0, err
    assert "holes      48 DEM nodes without a height" in out and "48 at a product's nodata value" in out
    assert "of the cameras' view area falls in DEM holes" in err  # the void is in view: said
    # Camera z - agl = the terrain below each camera: the datum check passes on 3 points ...
    gap = float(out.split("DEM - reference = ")[1].split(" m")[0])
    assert abs(gap) < 0.3 and "3 points), within 10.0 m" in out  # the sine's interpolation
    # ... and refuses to say so on fewer than stated (here 4).
    from uavid3d.geo.prepare import prepare_for_scene
    from uavid3d.store import read_scene

    st = prepare_for_scene(p, read_scene(scene), PrepareConfig(density=0.02, margin_m=300, datum_min_points=4),
                           out=tmp_path / "t4", overwrite=True)  # fmt: skip
    chk = st.index["datum_checks"][0]
    assert chk["ok"] is False and chk["n"] == 3 and "at least 4 needed" in chk["message"]


def test_gdem_prepare_names_the_part_of_the_view_the_dem_misses(tmp_path, capsys):
    """A DEM ending at world x ~ 0 misses the east of the view; one in the west margin only
    misses all of it (the datum check then had no point at all and was skipped in silence)."""
    fr = frame_ell()
    scene = make_scene(tmp_path / "ds", fr)
    H = 60
    west_half = write_point_tif(tmp_path / "west.tif", *posts(LON0, LAT0 + H * ARC, H, 41))
    rc, out, err = run(["gdem", "prepare", str(west_half), "--scene", str(scene), "--out",
                        str(tmp_path / "t"), "--density", "0.02", "--margin", "300"], capsys)  # fmt: skip
    assert rc == 2 and err.count("\n") == 1, err
    assert "west.tif: the DEM does not cover" in err and "of the cameras' view area" in err
    assert "the east of the view" in err or "the north-east of the view" in err or "south-east" in err
    lo_x = float(err.split("world x ")[1].split("..")[0])
    assert -5 < lo_x < 60  # it starts at the last post (world x ~ 0), to the view sampling
    margin_only = write_point_tif(tmp_path / "margin.tif", *posts(LON0 + 40 * DLON - 0.0105, LAT0 + H * ARC, H, 10))
    rc, out, err = run(["gdem", "prepare", str(margin_only), "--scene", str(scene), "--out",
                        str(tmp_path / "t2"), "--density", "0.02"], capsys)  # fmt: skip
    assert rc == 2 and "margin.tif: the DEM does not cover 100% of the cameras' view area" in err
    assert "the whole view" in err


def test_a_vrt_gdem_is_published_with_its_tiles(tmp_path):
    """The scene's gdem/ opens without the recipe's inputs: a VRT's tiles are copied next to
    it and the VRT names them relative to itself (builder/publish.py)."""
    import shutil

    from uavid3d.builder.publish import vrt_with_local_tiles

    H, W, split = 20, 30, 15
    z, tr = posts(LON0 - split * DLON, LAT0 + 0.012, H, W)
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    west = write_point_tif(tmp_path / "a/tile.tif", z[:, : split + 1], tr)
    tr_e = from_origin(LON0 - DLON / 2, LAT0 + 0.012 + ARC / 2, DLON, ARC)
    east = write_point_tif(tmp_path / "b/tile.tif", z[:, split:], tr_e)  # the same file name
    vrt = tmp_path / "mosaic.vrt"
    vrt.write_text(_vrt(tr, H, W, [(west, 0, split + 1), (east, split, W - split)]))
    data, tiles = vrt_with_local_tiles(vrt)
    assert [n for n, _ in tiles] == ["tile.tif", "001_tile.tif"]
    scene = tmp_path / "scene" / "gdem"
    scene.mkdir(parents=True)
    (scene / "mosaic.vrt").write_bytes(data)
    for name, p in tiles:
        shutil.copyfile(p, scene / name)
    shutil.rmtree(tmp_path / "a"), shutil.rmtree(tmp_path / "b")  # the inputs are gone
    with rasterio.open(scene / "mosaic.vrt") as ds:
        assert np.allclose(ds.read(1), z.astype(np.float32))
    vrt.write_text(_vrt(tr, H, W, [(tmp_path / "lost.tif", 0, W)]))
    with pytest.raises(InputError, match="its tile .*lost.tif does not exist"):
        vrt_with_local_tiles(vrt)
