"""The shared occlusion-aware projector against analytic geometry."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uavid3d.camera import Camera, look_at, transform_points
from uavid3d.project import project_points, zbuffer_reference

CAM = Camera.from_params(200.0, 200.0, 160.0, 120.0, 320, 240)


def plane_points(n=200_000, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-150, 150, (n, 2))
    return np.c_[xy, np.zeros(n)]


def test_plane_exact_z_depth():
    """Ground plane z=0 seen from 40 m at 45 deg: every filled pixel holds the exact z-depth of
    the plane along that pixel's ray (within the sub-pixel footprint of the point)."""
    T = look_at([0, 0, 40.0], [0, 40.0, 0])
    pts = plane_points()
    res = project_points(pts, CAM, T, return_index=True)
    filled = res.depth > 0
    assert filled.mean() > 0.25
    # exact z of the point that was kept in each pixel
    pc = transform_points(T, pts[res.index[filled]])
    np.testing.assert_allclose(res.depth[filled], pc[:, 2], rtol=1e-6)
    # analytic plane depth at the pixel centre: ray/plane intersection
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t
    rays_w = CAM.rays()[filled] @ R  # z=1 camera rays in world coordinates
    lam = -C[2] / rays_w[:, 2]  # the camera z of the hit, since rays have z = 1
    # The kept point is somewhere inside the pixel, so allow the plane's depth change across
    # one pixel (a fraction of a percent here).
    np.testing.assert_allclose(res.depth[filled], lam, rtol=0.01)
    # the index points back at the input point landing in that pixel
    uv = CAM.project(pc)
    rows, cols = np.nonzero(filled)
    np.testing.assert_array_equal(np.floor(uv[:, 0]), cols)
    np.testing.assert_array_equal(np.floor(uv[:, 1]), rows)


def test_wall_hides_ground_behind_it():
    """A wall between camera and ground: ground points behind it are rejected, ground points
    in front of it and the wall itself are kept."""
    rng = np.random.default_rng(1)
    T = look_at([0, 0, 30.0], [0, 60.0, 0])
    ground = np.c_[rng.uniform(-60, 60, 40_000), rng.uniform(0, 150, 40_000), np.zeros(40_000)]
    # Sparse wall at y = 50, 12 m high: sparse enough that plain z-buffering lets ground points
    # behind it through the gaps.
    wall = np.c_[rng.uniform(-20, 20, 1500), np.full(1500, 50.0), rng.uniform(0, 12, 1500)]
    pts = np.r_[ground, wall]
    is_wall = np.r_[np.zeros(len(ground), bool), np.ones(len(wall), bool)]
    res = project_points(pts, CAM, T, return_index=True)
    shown = res.index[res.index >= 0]
    # Which ground points are truly hidden by the wall (ray from camera crosses the wall
    # rectangle before reaching the point)?
    C = np.array([0, 0, 30.0])
    d = ground - C
    s = (50.0 - C[1]) / d[:, 1]
    hit = C + s[:, None] * d
    hidden = (d[:, 1] > 0) & (s < 1) & (np.abs(hit[:, 0]) < 20) & (hit[:, 2] > 0) & (hit[:, 2] < 12)
    shown_ground = shown[~is_wall[shown]]
    # Ground hidden well inside the wall's outline (1 m margin, more than the window's half
    # size at that range) never survives; near the outline the window cannot see the wall.
    core = hidden & (np.abs(hit[:, 0]) < 19) & (hit[:, 2] > 1) & (hit[:, 2] < 11)
    leaked = core[shown_ground]
    plain = project_points(pts, CAM, T, window=None, return_index=True)
    plain_shown = plain.index[plain.index >= 0]
    plain_leaked = hidden[plain_shown[~is_wall[plain_shown]]]
    assert plain_leaked.sum() > 100, "the scenario must leak through a plain z-buffer"
    assert leaked.sum() <= 0.005 * plain_leaked.sum()
    # visible ground in front of the wall is kept
    front = (ground[:, 1] < 40) & ~hidden
    in_front_shown = np.isin(np.flatnonzero(front), shown_ground)
    plain_front = np.isin(np.flatnonzero(front), plain_shown)
    assert in_front_shown.sum() >= 0.97 * plain_front.sum()
    # most wall pixels stay
    assert is_wall[shown].sum() >= 0.9 * is_wall[plain_shown].sum()
    assert res.n_occluded > 0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_independent_of_point_order(seed):
    rng = np.random.default_rng(seed)
    T = look_at([0, 0, 40.0], [0, 40.0, 0])
    pts = np.r_[plane_points(5000, seed), rng.uniform([-30, 0, 0], [30, 80, 15], (3000, 3))]
    pts = np.r_[pts, pts[:500]]  # exact duplicates (ties)
    perm = rng.permutation(len(pts))
    a = project_points(pts, CAM, T, return_index=True)
    b = project_points(pts[perm], CAM, T, return_index=True)
    np.testing.assert_array_equal(a.depth, b.depth)
    # same point shown (up to exact duplicates, which have equal coordinates)
    m = a.index >= 0
    np.testing.assert_array_equal(pts[a.index[m]], pts[perm][b.index[m]])


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), wh=st.sampled_from([1, 3, 5]), ww=st.sampled_from([3, 7, 9]),
       th=st.floats(0.0, 0.2))  # fmt: skip
def test_matches_plain_numpy_reference(seed, wh, ww, th):
    """The fast projector equals the independent per-point numpy implementation."""
    rng = np.random.default_rng(seed)
    T = look_at(rng.uniform(-5, 5, 3) + [0, 0, 45.0], [0, 45.0, 0])
    pts = np.r_[plane_points(20_000, seed), rng.uniform([-40, 0, 0], [40, 120, 25], (5000, 3))]
    fast = project_points(pts, CAM, T, window=(wh, ww), rel_threshold=th)
    ref = zbuffer_reference(pts, CAM, T, window=(wh, ww), rel_threshold=th)
    np.testing.assert_array_equal(fast, ref)


def test_points_behind_or_outside_are_dropped():
    T = np.eye(4)
    pts = np.array([[0, 0, -5.0], [0, 0, 10.0], [1e4, 0, 10.0], [0, 0, 0.0]])
    d = project_points(pts, CAM, T)
    assert np.count_nonzero(d) == 1
    assert d[120, 160] == pytest.approx(10.0)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="shape"):
        project_points(np.zeros((5, 2)), CAM, np.eye(4))
    with pytest.raises(ValueError, match="4x4"):
        project_points(np.zeros((5, 3)), CAM, np.eye(3))
    with pytest.raises(ValueError, match="odd"):
        project_points(np.zeros((5, 3)), CAM, np.eye(4), window=(4, 7))


def test_float32_cloud_matches_float64():
    T = look_at([0, 0, 40.0], [0, 40.0, 0])
    pts = plane_points(50_000)
    a = project_points(pts, CAM, T)
    b = project_points(pts.astype(np.float32), CAM, T)
    both = (a > 0) & (b > 0)
    assert both.sum() >= 0.99 * (a > 0).sum()
    np.testing.assert_allclose(a[both], b[both], rtol=1e-5)
