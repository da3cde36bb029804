"""GDEM pipeline: reading with nodata, reprojection + shift, vertical datum handling (offset,
grid, refusal of pyproj's ballpark, mismatch detection), grid-index triangulation,
densification density and coverage, tiles vs brute force, altitude sync and AGL.

Truth is independent of the code under test: closed-form terrain functions evaluated at the
points' own coordinates (inverse-projected with pyproj), point-in-triangle counts, and a
brute-force filter over every stored point."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import rasterio
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pyproj import Transformer
from rasterio.transform import from_origin

from uavid3d.camera import Camera, look_at
from uavid3d.cli.gdem import register
from uavid3d.errors import InputError
from uavid3d.geo.altitude import agl_from_absolute, altitude_sync
from uavid3d.geo.datums import normalize_datum, resolve_vertical_shift
from uavid3d.geo.dem import read_dem
from uavid3d.geo.densify import densify, grid_triangles
from uavid3d.geo.lidar import read_lidar_ground
from uavid3d.geo.prepare import PrepareConfig, prepare
from uavid3d.geo.tiles import TileStore, WorldFrame
from uavid3d.project import project_points

ARC = 1 / 3600
LON0, LAT0 = 7.0, 52.0  # Germany: 1.5" longitude spacing above 50 deg
UTM = "EPSG:32632"


def write_tif(path, z, transform, crs="EPSG:4326", nodata=-32767.0, tags=None):
    with rasterio.open(path, "w", driver="GTiff", height=z.shape[0], width=z.shape[1], count=1,
                       dtype="float32", crs=crs, transform=transform, nodata=nodata) as ds:  # fmt: skip
        ds.write(z.astype(np.float32), 1)
        if tags:
            ds.update_tags(**tags)


def geo_dem(tmp_path, f, *, H=60, W=80, name="dem.tif", hole=None, tags=None):
    """A TanDEM-X-like 1" x 1.5" DEM with z = f(lon, lat) at the pixel centres."""
    tr = from_origin(LON0, LAT0 + H * ARC, 1.5 * ARC, ARC)
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    lon, lat = tr.c + tr.a * jj, tr.f + tr.e * ii
    z = f(np.asarray(lon), np.asarray(lat))
    if hole is not None:
        z[hole] = -32767.0
    p = tmp_path / name
    write_tif(p, z, tr, tags=tags if tags is not None else {"VERTICAL_DATUM": "ellipsoidal"})
    return p


def world_frame(datum="EGM2008", zshift=0.0):
    t = Transformer.from_crs("EPSG:4326", UTM, always_xy=True)
    cx, cy = t.transform(LON0 + 40 * 1.5 * ARC, LAT0 + 30 * ARC)
    return WorldFrame(UTM, (round(cx, -1), round(cy, -1), zshift), datum)


def to_lonlat(fr, xy):
    t = Transformer.from_crs(UTM, "EPSG:4326", always_xy=True)
    return t.transform(xy[:, 0] + fr.shift[0], xy[:, 1] + fr.shift[1])


def plane(lon, lat):  # about 1.4 m per 100 m east, 4 m per 100 m north
    return 100.0 + (lon - LON0) * 2000.0 + (lat - LAT0) * 3600.0


BOUNDS = (-1200.0, -800.0, 1200.0, 800.0)


# -- datum -------------------------------------------------------------------------------------
def test_ballpark_is_refused_and_would_have_been_a_noop():
    # The hazard: with ballpark allowed pyproj "converts" EGM2008 heights by doing nothing.
    t = Transformer.from_crs("EPSG:4979", "EPSG:4326+3855", always_xy=True, allow_ballpark=True)
    assert t.transform(LON0, LAT0, 100.0)[2] == pytest.approx(100.0)
    with pytest.raises(InputError, match="ballpark"):
        resolve_vertical_shift("ellipsoidal", "EGM2008")
    assert resolve_vertical_shift("WGS84", "ellipsoidal").method == "none"
    assert normalize_datum("EGM2008 height") == "EGM2008"


def test_offset_reaches_scene_datum_and_shift(tmp_path):
    N = 45.3
    dem = geo_dem(tmp_path, lambda lo, la: plane(lo, la) + N)  # ellipsoidal = ortho + N
    fr = world_frame("DHHN2016", zshift=20.0)
    cfg = PrepareConfig(vertical_offset_m=-N, density=0.01)
    st_ = prepare(dem, tmp_path / "t", frame=fr, bounds_world=BOUNDS, config=cfg)
    P = st_.all_points().astype(np.float64)
    lon, lat = to_lonlat(fr, P)
    truth = plane(np.asarray(lon), np.asarray(lat)) - fr.shift[2]
    # Linear interpolation across 30 m cells of a function linear in lon/lat: cm-level.
    assert np.abs(P[:, 2] - truth).max() < 0.02
    assert st_.index["vertical"]["method"] == "offset"
    assert st_.index["crs"] == UTM and st_.index["global_shift"][2] == 20.0


def test_geoid_grid_sign_and_values(tmp_path):
    # N varies 40 -> 50 m from west to east; DEM ellipsoidal = plane + N.
    def und(lo, la):
        return 40.0 + (lo - LON0) * 300.0

    gt = from_origin(LON0 - 0.05, LAT0 + 0.1, 0.01, 0.01)
    jj, ii = np.meshgrid(np.arange(30) + 0.5, np.arange(20) + 0.5)
    glon, glat = gt.c + gt.a * jj, gt.f + gt.e * ii
    write_tif(tmp_path / "N.tif", und(np.asarray(glon), np.asarray(glat)), gt, nodata=None)
    dem = geo_dem(tmp_path, lambda lo, la: plane(lo, la) + und(lo, la))
    fr = world_frame("EGM2008")
    cfg = PrepareConfig(geoid_grid=str(tmp_path / "N.tif"), density=0.01)
    st_ = prepare(dem, tmp_path / "t", frame=fr, bounds_world=BOUNDS, config=cfg)
    P = st_.all_points().astype(np.float64)
    lon, lat = to_lonlat(fr, P)
    assert np.abs(P[:, 2] - plane(np.asarray(lon), np.asarray(lat))).max() < 0.03
    assert st_.index["vertical"]["grid_sign"] == -1.0


def test_datum_mismatch_is_detected_and_reported(tmp_path):
    N = 45.3
    dem = geo_dem(tmp_path, lambda lo, la: plane(lo, la) + N)
    fr = world_frame("DHHN2016")
    rng = np.random.default_rng(1)
    xy = rng.uniform(-600, 600, (200, 2))
    lon, lat = to_lonlat(fr, xy)
    lidar = np.c_[xy, plane(np.asarray(lon), np.asarray(lat)) + rng.normal(0, 0.5, 200)]
    # Wrongly declared as already in DHHN2016: the 45 m gap must stop the preparation.
    cfg = PrepareConfig(dem_datum="DHHN2016", density=0.005)
    with pytest.raises(InputError, match=r"mismatch.*\+45\.\d\d m.*--vertical-offset -45"):
        prepare(dem, tmp_path / "bad", frame=fr, bounds_world=BOUNDS, config=cfg,
                     reference=("lidar", lidar))  # fmt: skip
    assert not (tmp_path / "bad" / "index.json").exists()
    ok = prepare(dem, tmp_path / "good", frame=fr, bounds_world=BOUNDS,
                      config=PrepareConfig(vertical_offset_m=-N, density=0.005),
                      reference=("lidar", lidar))  # fmt: skip
    chk = ok.index["datum_checks"][0]
    assert chk["ok"] and abs(chk["median_m"]) < 0.3


def test_lidar_las_reference_through_the_cli(tmp_path):
    import laspy

    N = 38.4
    dem = geo_dem(tmp_path, lambda lo, la: plane(lo, la) + N)
    fr = world_frame("EGM2008")
    rng = np.random.default_rng(2)
    xy = rng.uniform(-500, 500, (300, 2))
    lon, lat = to_lonlat(fr, xy)
    hdr = laspy.LasHeader(point_format=3, version="1.4")
    hdr.offsets = [fr.shift[0], fr.shift[1], 0]
    hdr.scales = [0.01, 0.01, 0.01]
    hdr.add_crs(__import__("pyproj").CRS.from_user_input(UTM))
    las = laspy.LasData(hdr)
    las.x, las.y = xy[:, 0] + fr.shift[0], xy[:, 1] + fr.shift[1]
    las.z = plane(np.asarray(lon), np.asarray(lat))
    las.classification = np.full(300, 2, np.uint8)
    las.write(tmp_path / "g.las")
    got = read_lidar_ground(tmp_path / "g.las", fr)
    assert (
        len(got) == 300 and np.abs(np.sort(got[:, 2]) - np.sort(las.z - fr.shift[2])).max() < 0.02
    )
    # CLI with a scene folder; the DEM declares nothing -> --dem-datum needed, mismatch -> exit.
    from uavid3d.store import FrameRecord, SceneMeta, SceneWriter

    cam = Camera.from_fov(70, 64, 32)
    with SceneWriter(tmp_path / "ds", SceneMeta("s1", UTM, fr.shift, "EGM2008",
                                                image_size=(32, 64))) as w:  # fmt: skip
        w.add_frame(FrameRecord("q_000000", "q", 0, "dense", cam,
                                look_at([0, 0, 140], [0, 50, 100])), None, None)  # fmt: skip
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    common = ["gdem", "prepare", str(dem), "--scene", str(tmp_path / "ds" / "s1"), "--density",
              "0.005", "--lidar", str(tmp_path / "g.las"), "--margin", "300"]  # fmt: skip
    a = parser.parse_args(common + ["--dem-datum", "EGM2008", "--out", str(tmp_path / "x")])
    with pytest.raises(InputError, match="mismatch"):
        a.func(a)
    a = parser.parse_args(common + ["--vertical-offset", str(-N), "--out", str(tmp_path / "y")])
    assert a.func(a) == 0
    a = parser.parse_args(["gdem", "info", str(tmp_path / "y")])
    assert a.func(a) == 0


def test_undeclared_datum_is_refused(tmp_path):
    dem = geo_dem(tmp_path, plane, tags={})
    with pytest.raises(InputError, match="does not declare its vertical datum"):
        prepare(dem, tmp_path / "t", frame=world_frame(), bounds_world=BOUNDS)


# -- reading, triangulation, densification -------------------------------------------------------
def test_windowed_read_respects_nodata_and_window(tmp_path):
    hole = (slice(20, 30), slice(30, 45))
    p = geo_dem(tmp_path, plane, hole=hole)
    d = read_dem(p)
    assert np.isnan(d.z[hole]).all() and np.isfinite(d.z).sum() == d.z.size - 150
    lonb = (LON0 + 10 * 1.5 * ARC, LAT0 + 10 * ARC, LON0 + 20 * 1.5 * ARC, LAT0 + 20 * ARC)
    w = read_dem(p, bounds=lonb, pad=0)
    assert w.z.shape == (10, 10) and w.window == (40, 10, 10, 10)
    with pytest.raises(InputError, match="does not overlap"):
        read_dem(p, bounds=(10, 10, 11, 11))


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 9), st.integers(2, 9), st.integers(0, 2**31 - 1))
def test_grid_triangles_cover_valid_cells_only(R, C, seed):
    valid = np.random.default_rng(seed).random((R, C)) > 0.3
    tri = grid_triangles(valid)
    rr, cc = np.divmod(tri, C)
    assert valid.ravel()[tri].all()
    # Each triangle stays inside one grid cell: no sliver across a hole or the hull.
    assert (np.ptp(rr, axis=1) <= 1).all() and (np.ptp(cc, axis=1) <= 1).all()
    # Area in index space = full cells + half of the three-corner cells.
    q = valid[:-1, :-1].astype(int) + valid[:-1, 1:] + valid[1:, :-1] + valid[1:, 1:]
    a = 0.5 * np.abs((rr[:, 1] - rr[:, 0]) * (cc[:, 2] - cc[:, 0])
                     - (rr[:, 2] - rr[:, 0]) * (cc[:, 1] - cc[:, 0]))  # fmt: skip
    assert a.sum() == pytest.approx((q == 4).sum() + 0.5 * (q == 3).sum())


def _point_in_tri_counts(P, nodes, tri):
    a, b, c = nodes[tri[:, 0], :2], nodes[tri[:, 1], :2], nodes[tri[:, 2], :2]
    counts = np.zeros(len(tri), int)
    for k in range(len(tri)):  # independent of densify: barycentric sign test
        v0, v1, v2 = c[k] - a[k], b[k] - a[k], P[:, :2] - a[k]
        den = v0[0] * v1[1] - v1[0] * v0[1]
        u = (v2[:, 0] * v1[1] - v1[0] * v2[:, 1]) / den
        v = (v0[0] * v2[:, 1] - v2[:, 0] * v0[1]) / den
        counts[k] = np.count_nonzero((u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9))
    return counts


def test_densify_density_and_coverage():
    # A 30 m grid in a projected CRS with an L-shaped valid area and a hole.
    R, C = 12, 14
    yy, xx = np.mgrid[0:R, 0:C] * 30.0
    z = 0.2 * xx  # 11.3 deg slope along x
    valid = np.ones((R, C), bool)
    valid[:6, 8:] = False  # notch: the convex hull would cover it
    valid[8:10, 3:5] = False  # hole
    nodes = np.c_[xx.ravel(), yy.ravel(), z.ravel()]
    tri = grid_triangles(valid)
    dens = 0.05
    P = densify(nodes, tri, dens, seed=3)
    cells = (valid[:-1, :-1] & valid[:-1, 1:] & valid[1:, :-1] & valid[1:, 1:]).sum()
    q = valid[:-1, :-1].astype(int) + valid[:-1, 1:] + valid[1:, :-1] + valid[1:, 1:]
    area_h = 900.0 * (cells + 0.5 * (q == 3).sum())
    area_s = area_h * np.hypot(1, 0.2)  # surface area of the slope
    assert abs(len(P) - dens * area_s) <= 1
    Ph = densify(nodes, tri, dens, seed=3, area="horizontal")
    assert abs(len(Ph) - dens * area_h) <= 1
    # Every point on the surface, none in the notch or the hole.
    np.testing.assert_allclose(P[:, 2], 0.2 * P[:, 0], atol=1e-9)
    # A point's grid cell has three or four valid corners (else the cell is a hole/notch).
    ci = np.clip((P[:, 0] // 30).astype(int), 0, C - 2)
    ri = np.clip((P[:, 1] // 30).astype(int), 0, R - 2)
    assert np.all(q[ri, ci] >= 3)
    assert not np.any((P[:, 0] > 7 * 30 + 1e-6) & (P[:, 1] < 5 * 30 - 1e-6))  # the notch
    # Coverage: each triangle holds the floor or the ceil of its expected count.
    counts = _point_in_tri_counts(P, nodes, tri)
    e1 = nodes[tri[:, 1]] - nodes[tri[:, 0]]
    e2 = nodes[tri[:, 2]] - nodes[tri[:, 0]]
    expect = dens * 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    assert np.all(counts >= np.floor(expect)) and np.all(counts <= np.ceil(expect) + 0)
    # Seeded.
    np.testing.assert_array_equal(P, densify(nodes, tri, dens, seed=3))
    assert not np.array_equal(P, densify(nodes, tri, dens, seed=4))


# -- tiles ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def store(tmp_path_factory):
    rng = np.random.default_rng(0)
    P = np.c_[rng.uniform(-900, 700, (60_000, 2)), rng.normal(0, 3, 60_000)]
    fr = WorldFrame(UTM, (400000.0, 5800000.0, 0.0), "EGM2008")
    return TileStore.write(tmp_path_factory.mktemp("tiles"), P, frame=fr, tile_size=150.0)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(cx=st.floats(-1000, 800), cy=st.floats(-1000, 800), r=st.floats(1, 700),
       heading=st.one_of(st.none(), st.floats(0, 360)), half=st.floats(1, 179))  # fmt: skip
def test_tile_query_equals_brute_force(store, cx, cy, r, heading, half):
    allp = store.all_points()
    got = store.query((cx, cy), r, heading, half)
    d = allp[:, :2].astype(np.float64) - [cx, cy]
    keep = np.hypot(d[:, 0], d[:, 1]) <= r
    if heading is not None:
        az = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
        diff = np.abs((az - heading + 180) % 360 - 180)
        keep &= diff <= half + 1e-7
    want = allp[keep]
    assert len(got) == len(want)
    key = lambda a: a[np.lexsort(a.T)]  # noqa: E731
    np.testing.assert_array_equal(key(got), key(want))


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(pitch=st.floats(5, 90), heading=st.floats(0, 360), x=st.floats(-300, 300),
       y=st.floats(-300, 300), h=st.floats(20, 120))  # fmt: skip
def test_view_query_loses_no_visible_point(store, pitch, heading, x, y, h):
    cam = Camera.from_fov(72, 256, 128)
    a, p = np.radians(heading), np.radians(pitch)
    fwd = np.array([np.sin(a) * np.cos(p), np.cos(a) * np.cos(p), -np.sin(p)])
    C = np.array([x, y, h])
    T = look_at(C, C + fwd, up=(0, 0, 1) if pitch < 89.9 else (np.sin(a), np.cos(a), 0))
    full = project_points(store.all_points(), cam, T, window=None)
    full[full > 150] = 0
    part = project_points(store.query_view(cam, T, 150.0), cam, T, window=None)
    part[part > 150] = 0
    np.testing.assert_array_equal(full, part)


def test_tiles_are_grid_and_cached(store):
    n = store.n_points
    assert n == 60_000 == sum(len(store._load(k)) for k in store._tiles)
    assert all(e["bounds"][2] - e["bounds"][0] == 150.0 for e in store.index["tiles"])


# -- altitude ------------------------------------------------------------------------------------
def test_altitude_sync_and_agl(tmp_path):
    N = 40.0
    dem = geo_dem(tmp_path, lambda lo, la: plane(lo, la) + N)
    fr = world_frame("EGM2008", zshift=50.0)
    st_ = prepare(dem, tmp_path / "t", frame=fr, bounds_world=BOUNDS,
                       config=PrepareConfig(vertical_offset_m=-N, density=0.002))  # fmt: skip
    s = st_.surface
    xy = np.array([123.0, -77.0])
    lon, lat = to_lonlat(fr, xy[None])
    ground = plane(np.asarray(lon), np.asarray(lat))[0] - 50.0
    # Nearest DEM post (paper) is within half a post of the truth on this slope (< 1.2 m).
    shift = altitude_sync(rel_alt_ref=0.0, ref_xy=xy, surface=s)
    assert abs(shift - ground) < 1.2
    node = s.nearest_node(*xy)[0]
    assert np.hypot(*(node[:2] - xy)) < 30
    exact = altitude_sync(
        rel_alt_ref=2.0, ref_xy=xy, surface=s, ref_agl=2.0, method="bilinear"
    )
    assert exact == pytest.approx(ground, abs=0.02)
    # AGL of a camera 45 m above the ground: absolute height minus the DEM below it.
    T = look_at([xy[0], xy[1], ground + 45.0], [xy[0], xy[1] + 50, ground])
    assert st_.agl(T) == pytest.approx(45.0, abs=0.02)
    assert agl_from_absolute(ground + 45.0, xy[0], xy[1], s) == pytest.approx(45.0, abs=0.02)
    with pytest.raises(InputError, match="outside the DEM"):
        altitude_sync(0.0, (1e5, 1e5), s)
