"""Georeferencing on analytic clouds with a known similarity (no images needed), and its
readers (LAS/LAZ, GCP file, flight log)."""

from __future__ import annotations

import laspy
import numpy as np
import pycolmap
import pyproj
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uavid3d.builder.georeg_init import align_line
from uavid3d.builder.icp import (
    lidar_normals,
    robust_refine,
    scaled_icp,
    sim3_from_matrix,
    sim3_matrix,
    statistical_outlier_removal,
)
from uavid3d.errors import InputError
from uavid3d.geo.flightlog import read_flight_log as read_flightlog
from uavid3d.geo.gcp import read_gcp_file
from uavid3d.geo.lidar import lidar_crs, read_lidar


def rot(axis, deg):
    return np.asarray(pycolmap.Rotation3d(np.radians(deg) * np.asarray(axis, float) / np.linalg.norm(axis)).matrix())


def urban_surface(rng, n, *, size=160.0):
    """Points on a gently rolling ground with box buildings (roofs and walls), (n, 3)."""
    pts = []
    boxes = [(rng.uniform(-60, 60), rng.uniform(-60, 60), rng.uniform(8, 20), rng.uniform(8, 20), rng.uniform(6, 18))
             for _ in range(14)]  # fmt: skip
    ground = lambda x, y: 1.5 * np.sin(x / 40) * np.cos(y / 55)  # noqa: E731
    m = int(n * 0.6)
    xy = rng.uniform(-size / 2, size / 2, (m, 2))
    pts.append(np.c_[xy, ground(xy[:, 0], xy[:, 1])])
    k = (n - m) // len(boxes)
    for x, y, w, lng, h in boxes:
        z0 = ground(x, y)
        r = rng.uniform(0, 1, (k, 3))
        roof = np.c_[x + (r[:, 0] - 0.5) * w, y + (r[:, 1] - 0.5) * lng, np.full(k, z0 + h)]
        wall = np.c_[x + (r[:, 0] - 0.5) * w, np.full(k, y - lng / 2), z0 + r[:, 2] * h]
        side = rng.uniform(0, 1, k) < 0.5
        pts.append(np.where(side[:, None], roof, wall))
    return np.concatenate(pts)


def test_scaled_icp_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    lidar = urban_surface(rng, 120_000)
    world = urban_surface(np.random.default_rng(0), 20_000)  # same buildings, other samples
    world = world[rng.permutation(len(world))] + rng.normal(0, 0.02, world.shape)
    true = sim3_matrix(7.3, rot([0.2, -0.4, 1.0], 25.0), np.array([12.0, -40.0, 3.0]))  # model -> world
    model = (world - true[:3, 3]) @ np.linalg.inv(true[:3, :3]).T
    # Start as the GCPs would: 5 % scale, 5 deg and 8 m off.
    init = sim3_matrix(7.3 * 1.05, rot([1, 1, 0.3], 5.0) @ rot([0.2, -0.4, 1.0], 25.0), np.array([18.0, -35.0, 1.0]))
    M, levels = scaled_icp(model, lidar, init, voxels=[8.0, 4.0, 2.0, 1.0, 0.5, 0.25])
    s, R, t = sim3_from_matrix(M)
    assert abs(s / 7.3 - 1) < 0.002, levels
    got = model @ M[:3, :3].T + M[:3, 3]
    assert np.median(np.linalg.norm(got - world, axis=1)) < 0.08
    assert [lv["voxel_m"] for lv in levels] == [8.0, 4.0, 2.0, 1.0, 0.5, 0.25]


def test_scaled_icp_stops_where_the_scale_collapses():
    """A cloud whose only correspondences are one tiny cluster: the best similarity onto it has
    scale ~0 (what flat, low-structure ground did to the scale level by level). The collapsed
    level is rejected and the estimate before it returned, instead of a NaN similarity that
    broke the build (numpy's SVD did not converge)."""
    rng = np.random.default_rng(1)
    model = urban_surface(rng, 5_000, size=40.0)
    cluster = rng.normal(0, 1e-6, (200, 3)) + [3.0, -2.0, 1.0]
    init = sim3_matrix(2.0, rot([0, 0, 1], 30.0), np.array([1.0, 2.0, 3.0]))
    M, levels = scaled_icp(model, cluster, init, voxels=[8.0, 4.0], max_corr_factor=100)
    assert "collapsed" in levels[-1]["rejected"] and len(levels) == 1
    np.testing.assert_array_equal(M, init)
    assert sim3_from_matrix(M)[0] == pytest.approx(2.0)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="not a similarity"):
        sim3_from_matrix(mirror)
    with pytest.raises(ValueError, match="not a similarity"):
        sim3_from_matrix(np.diag([0.0, 0.0, 0.0, 1.0]))


def test_robust_refinement_with_gcps_fixes_what_flat_ground_leaves_loose():
    """Flat ground pins height and tilt, not the horizontal position: a LiDAR-only refinement
    from a start 0.5 m off sideways stays off; the GCPs bring it back."""
    rng = np.random.default_rng(4)
    g = rng.uniform(-100, 100, (60000, 2))
    lidar = np.c_[g, 0.3 * np.sin(g[:, 0] / 70)]  # nearly flat, no buildings
    world = lidar[rng.choice(len(lidar), 8000, replace=False)] + rng.normal(0, 0.03, (8000, 3))
    true = sim3_matrix(2.0, rot([0, 0, 1], 30.0), np.array([5.0, 3.0, 1.0]))
    inv = np.linalg.inv(true)
    model = world @ inv[:3, :3].T + inv[:3, 3]
    start = true.copy()
    start[:3, 3] += [0.5, -0.4, 0.2]
    gw = np.c_[rng.uniform(-80, 80, (6, 2)), np.zeros(6)]
    gm = gw @ inv[:3, :3].T + inv[:3, 3]
    n = lidar_normals(lidar)
    M1, _ = robust_refine(model, lidar, n, start, scale=False)
    M2, rep = robust_refine(model, lidar, n, start, gcp_src=gm, gcp_tgt=gw + rng.normal(0, 0.03, (6, 3)))
    off = lambda M: np.abs(M[:3, 3] - true[:3, 3])  # noqa: E731
    assert off(M1)[2] < 0.05 and max(off(M1)[:2]) > 0.3  # height fixed, sideways not
    assert max(off(M2)) < 0.05 and rep["gcps"] == 6 and abs(sim3_from_matrix(M2)[0] / 2.0 - 1) < 1e-3


def test_straight_line_needs_the_ground_for_its_roll():
    rng = np.random.default_rng(1)
    true = sim3_matrix(3.0, rot([0.3, 0.1, 1.0], 70.0) @ rot([1, 0, 0], 12.0), np.array([100.0, 50.0, 40.0]))
    Minv = np.linalg.inv(true)
    # World: cameras on a straight line 45 m above a flat ground.
    c_world = np.c_[np.linspace(-60, 60, 25), np.zeros(25), np.full(25, 45.0)]
    g_world = np.c_[rng.uniform(-80, 80, (2000, 2)) + [0, 40], rng.normal(0, 0.3, 2000)]
    to_model = lambda p: p @ Minv[:3, :3].T + Minv[:3, 3]  # noqa: E731
    c_model, g_model = to_model(c_world), to_model(g_world)
    # Pure camera positions are degenerate on a line: the roll about it is free.
    assert pycolmap.estimate_sim3d(c_model, c_world) is None
    gps = c_world + rng.normal(0, 0.5, c_world.shape)
    M = align_line(c_model, gps, g_model)
    s, R, _ = sim3_from_matrix(M)
    ang = np.degrees(np.arccos(np.clip((np.trace(R.T @ true[:3, :3] / 3.0) - 1) / 2, -1, 1)))
    assert abs(s / 3.0 - 1) < 0.02 and ang < 1.5
    err = np.linalg.norm(g_model @ M[:3, :3].T + M[:3, 3] - g_world, axis=1)
    assert np.median(err) < 2.0  # close enough for ICP to take over


def test_statistical_outlier_removal():
    rng = np.random.default_rng(2)
    good = urban_surface(rng, 5000)
    bad = np.c_[rng.uniform(-80, 80, (60, 2)), rng.uniform(40, 120, 60)]  # floating far above (SfM noise)
    keep = statistical_outlier_removal(np.r_[good, bad], 20, 2.0)
    assert np.isin(np.arange(5000), keep).mean() > 0.95
    assert np.isin(np.arange(5000, 5060), keep).mean() < 0.1


def write_las(path, pts, cls, crs="EPSG:25832"):
    hdr = laspy.LasHeader(point_format=6, version="1.4")
    hdr.scales = [0.001] * 3
    hdr.offsets = np.floor(pts.min(0))
    if crs:
        hdr.add_crs(pyproj.CRS(crs))
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = pts.T
    las.classification = cls
    las.write(str(path))


@pytest.mark.parametrize("ext", ["las", "laz"])
def test_read_lidar_crops_filters_and_shifts(tmp_path, ext):
    rng = np.random.default_rng(3)
    shift = np.array([365000.0, 5786000.0, 0.0])
    pts = shift + np.c_[rng.uniform(0, 200, (5000, 2)), rng.uniform(40, 60, 5000)]
    cls = rng.choice([2, 5, 6], 5000).astype(np.uint8)
    p = tmp_path / f"tile.{ext}"
    write_las(p, pts, cls)
    assert lidar_crs(p).to_epsg() == 25832
    xyz, c = read_lidar([p], shift=shift, bbox=(50, 50, 150, 150), classes=[2, 6], chunk=777)
    inside = (pts[:, 0] - shift[0] >= 50) & (pts[:, 0] - shift[0] <= 150) & (pts[:, 1] - shift[1] >= 50) & (pts[:, 1] - shift[1] <= 150)
    want = inside & np.isin(cls, [2, 6])
    assert len(xyz) == want.sum() and set(np.unique(c)) <= {2, 6}
    assert np.allclose(np.sort(xyz[:, 2]), np.sort(pts[want, 2]), atol=1e-3)
    assert np.abs(xyz[:, :2]).max() < 200  # shifted, near the origin


def test_unreadable_las_names_the_file(tmp_path):
    p = tmp_path / "broken.laz"
    p.write_bytes(b"\x00" * 300)
    with pytest.raises(InputError, match=f"{p}: not a readable LAS/LAZ file"):
        lidar_crs(p)
    with pytest.raises(InputError, match="LiDAR file not found"):
        lidar_crs(tmp_path / "missing.las")


def test_gcp_file(tmp_path):
    p = tmp_path / "gcp_list.txt"
    p.write_text("WGS84 UTM 32N\n365000.0 5786000.0 41.2 100.5 200.25 seq1/Images/000003.png gcp_a01\n"
                 "365010.0 5786000.0 41.0 10 20 seq1/Images/000004.png\n")  # fmt: skip
    g = read_gcp_file(p)
    assert g.crs.to_epsg() == 32632 and len(g.rows) == 2
    assert g.rows[0]["name"] == "gcp_a01" and np.allclose(g.rows[0]["uv"], [100.5, 200.25])
    p.write_text("EPSG:25832\n365000.0 5786000.0 41.2 100.5 seq1.png\n")
    with pytest.raises(InputError, match=f"{p}: line 2: expected"):
        read_gcp_file(p)
    p.write_text("+proj=longlat +datum=WGS84\n1 2 3 4 5 a.png g\n")
    with pytest.raises(InputError, match="line 1: GCPs must be in a projected CRS"):
        read_gcp_file(p)


def test_flightlog_reader(tmp_path):
    p = tmp_path / "seq1.csv"
    p.write_text("time_s,image,lat,lon,abs_alt_m,rel_alt_m\n-20.0,,52.2,7.02,81.1,0.0\n0.0,000000.png,52.21,7.021,127.5,45.0\n")
    log = read_flightlog(p)
    assert list(log["image"]) == ["", "000000.png"] and np.allclose(log["alt"], [81.1, 127.5])
    p.write_text("when,where\n1,2\n")
    with pytest.raises(InputError, match=f"{p}: flight log needs"):
        read_flightlog(p)


# -- the flight-log start on a near-straight line (issue 15: a tiny 8-frame build came out upside
# down, 84 m above the LiDAR: the Sim3 of the positions fixed the roll about the line from GPS
# noise; the line + ground-plane construction orients it from the cameras' viewing directions).
def _line_world(rng, depression_deg, heading_deg, reverse, n=8, length=20.0):
    """Cameras on a 20 m flight line wiggling sideways by about the GPS noise (the tiny world's
    flight: too straight for the positions to fix the roll, not straight enough for the old
    singular-value test), 45 m above flat ground, looking down at ``depression_deg``."""
    x = np.linspace(-length / 2, length / 2, n)[::-1 if reverse else 1]
    c = np.c_[x, rng.normal(0, 0.5, n), 45 + rng.normal(0, 0.3, n)]
    d, h = np.radians(depression_deg), np.radians(heading_deg)
    v = np.tile([np.cos(d) * np.cos(h), np.cos(d) * np.sin(h), -np.sin(d)], (n, 1))
    g = np.c_[rng.uniform(-60, 60, (300, 2)), rng.normal(0, 0.3, 300)]
    return c, c + rng.normal(0, 0.8, c.shape), v, g


def _tilt_deg(M, true) -> float:
    """Angle between the world up the estimate gives the model and the true one."""
    up = [sim3_from_matrix(T)[1].T @ [0.0, 0.0, 1.0] for T in (M, true)]
    up = [u / np.linalg.norm(u) for u in up]
    return float(np.degrees(np.arccos(np.clip(up[0] @ up[1], -1, 1))))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(0.2, 5.0), depression=st.floats(35, 90),
       heading=st.floats(-180, 180), reverse=st.booleans())  # fmt: skip
def test_flightlog_start_on_a_near_straight_line_is_upright(seed, scale, depression, heading, reverse):
    from scipy.spatial.transform import Rotation

    from uavid3d.builder.georeg_init import flightlog_similarity

    rng = np.random.default_rng(seed)
    true = sim3_matrix(scale, Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 50, 3))
    Minv = np.linalg.inv(true)
    c, gps, v, g = _line_world(rng, depression, heading, reverse)
    cm, gm, vm = c @ Minv[:3, :3].T + Minv[:3, 3], g @ Minv[:3, :3].T + Minv[:3, 3], v @ Minv[:3, :3].T
    M, rep = flightlog_similarity(cm, gps, vm, gm, 6.0)
    R = sim3_from_matrix(M)[1]
    # Upright: the cameras look down and the ground is below them; the tilt is what 0.8 m of GPS
    # noise leaves of a 20 m line's pitch (std ~2 deg; the positions' Sim3 alone: 17 of 300
    # draws upside down, 83 off by more than 10 deg), the scale what it leaves of the line's
    # length over 8 positions (std ~4 %).
    assert np.mean(vm @ R.T, axis=0)[2] < 0
    assert np.median(gm @ M[:3, :3].T + M[:3, 3], axis=0)[2] < np.min(gps[:, 2]) - 30
    assert _tilt_deg(M, true) < 10.0 and abs(sim3_from_matrix(M)[0] / scale - 1) < 0.2
    assert rep["degenerate_line"]


def test_flightlog_start_keeps_the_sim3_of_a_wide_flight():
    """A 100 m flight with 60 m of cross-track extent fixes the roll from the positions alone."""
    from scipy.spatial.transform import Rotation

    from uavid3d.builder.georeg_init import flightlog_similarity

    rng = np.random.default_rng(3)
    true = sim3_matrix(2.0, Rotation.random(random_state=3).as_matrix(), np.array([10.0, -20.0, 5.0]))
    Minv = np.linalg.inv(true)
    c, gps, v, g = _line_world(rng, 60, 0, False, n=20, length=100.0)
    c[:, 1] += 60 * np.sin(np.linspace(0, np.pi, 20))
    gps[:, 1] += 60 * np.sin(np.linspace(0, np.pi, 20))
    cm, gm, vm = c @ Minv[:3, :3].T + Minv[:3, 3], g @ Minv[:3, :3].T + Minv[:3, 3], v @ Minv[:3, :3].T
    M, rep = flightlog_similarity(cm, gps, vm, gm, 6.0)
    assert not rep["degenerate_line"] and rep["roll_std_rad"] < 0.02
    assert _tilt_deg(M, true) < 2.0


def test_align_line_takes_up_from_the_viewing_directions():
    """Cameras 30 m above a ridge, 100 m behind its edge, looking 35 deg down at the slope that
    falls at 20 deg beyond it (the SfM points lie on the slope only): the cameras are below the
    plane through the points' median, so that side test turns the model upside down; the
    viewing directions do not."""
    rng = np.random.default_rng(0)
    n = 8
    c = np.c_[np.linspace(-110, -90, n), np.zeros(n), np.full(n, 30.0)]
    x = rng.uniform(0, 300, 400)
    g = np.c_[x, rng.uniform(-80, 80, 400), -x * np.tan(np.radians(20)) + rng.normal(0, 0.3, 400)]
    v = np.tile([np.cos(np.radians(35)), 0, -np.sin(np.radians(35))], (n, 1))
    gps = c + rng.normal(0, 0.3, c.shape)

    def upright(M):
        R = sim3_from_matrix(M)[1]
        below = np.median(g @ M[:3, :3].T + M[:3, 3], axis=0)[2] < 0  # under cameras at 30 m
        return bool(np.mean(v @ R.T, axis=0)[2] < 0 and below)

    assert upright(align_line(c, gps, g, v))
    assert not upright(align_line(c, gps, g))  # the side of the median: upside down
