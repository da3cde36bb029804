"""Ground segmentation: h* against closed-form ray/plane depth, the adapted CSF against the
known ground of an analytic frame (IoU), its guards, silence and determinism, and normals."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uavid3d.camera import Camera, look_at, pose_angles
from uavid3d.ground import (
    CSF_DETREND,
    CSF_FAST,
    CSFParams,
    GroundError,
    csf_ground_mask,
    flat_ground_disparity,
    normals_ground_mask,
    run_csf,
)
from uavid3d.scaling.analytic import AnalyticScene, city, render, ssi_prediction

CAM = Camera.from_fov(72, 1024, 512)
S_BAR, T_BAR = 0.02, 0.001  # the exact warp used to build rel below: disp = S * rel + T


def pose(pitch, heading=0.0, roll=0.0, h=45.0, x=0.0, y=0.0):
    """cam_from_world at height h, optical axis ``pitch`` below the horizon, rolled."""
    a, p = np.radians(heading), np.radians(pitch)
    fwd = np.array([np.sin(a) * np.cos(p), np.cos(a) * np.cos(p), -np.sin(p)])
    T = look_at([x, y, h], np.array([x, y, h]) + fwd)
    c, s = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])  # roll about the optical axis
    T[:3, :3] = Rz @ T[:3, :3]
    T[:3, 3] = -T[:3, :3] @ np.array([x, y, h])
    return T


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


# -- h* ------------------------------------------------------------------------------------------
def test_hstar_matches_row_formula_without_roll():
    cam = Camera.from_fov(72, 256, 128)
    for pitch in (20.0, 45.0, 70.0):
        T = pose(pitch, heading=33.0, h=45.0)
        hs = flat_ground_disparity(cam, T, 45.0)
        v = np.arange(cam.height) + 0.5
        beta = np.arctan((v - cam.cy) / cam.fy)  # ray angle below the optical axis
        # Textbook: ray length h / sin(pitch + beta), z-depth = length * cos(beta).
        z = 45.0 / np.sin(np.radians(pitch) + beta) * np.cos(beta)
        want = np.where(np.radians(pitch) + beta > 0, 1 / z, 0.0)
        np.testing.assert_allclose(
            hs, np.repeat(want[:, None], cam.width, 1), rtol=1e-12, atol=1e-15
        )


@settings(max_examples=30, deadline=None)
@given(pitch=st.floats(5, 89), roll=st.floats(-30, 30), heading=st.floats(0, 360),
       h=st.floats(5, 300))  # fmt: skip
def test_hstar_equals_ray_plane_intersection(pitch, roll, heading, h):
    cam = Camera.from_fov(60, 64, 32)
    T = pose(pitch, heading, roll, h=h, x=12.0, y=-7.0)
    assert abs(pose_angles(T)["pitch"] - pitch) < 1e-6
    depth, _ = render(cam, T, AnalyticScene())  # independent ray/plane code
    hs = flat_ground_disparity(cam, T, h)
    want = np.where(depth > 0, 1 / np.where(depth > 0, depth, 1), 0)
    np.testing.assert_allclose(hs, want, rtol=1e-9, atol=1e-12)


def test_hstar_rejects_bad_agl():
    with pytest.raises(GroundError):
        flat_ground_disparity(CAM, pose(45), float("nan"))


# -- adapted CSF ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def urban():
    T = pose(45.0, heading=10.0, roll=2.0, h=45.0)
    depth, ground = render(CAM, T, city(1, n=60, extent=250))
    rel = ssi_prediction(depth, scale=S_BAR, shift=T_BAR)
    return T, depth, ground, rel


def test_csf_mask_vs_known_ground(urban, capfd, tmp_path, monkeypatch):
    T, depth, ground, rel = urban
    monkeypatch.chdir(tmp_path)
    small = csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR, params=CSF_FAST)
    full = csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR)  # the paper's: full res
    out = capfd.readouterr()
    assert "[0]" not in out.out and "Configuring" not in out.out  # C++ progress silenced
    assert os.listdir(tmp_path) == []  # no cloth_nodes.txt
    iou_small, iou_full = iou(small.mask, ground), iou(full.mask, ground)
    print(f"CSF IoU vs known ground: 64x128 {iou_small:.4f}, full-res {iou_full:.4f}")
    assert iou_full > 0.97 and iou_small > 0.95
    assert small.mask.shape == ground.shape and small.mask_small.shape == (64, 128)
    # cf recovers the metric scale (the rough scaling is exact here): ~1.
    assert small.cf == pytest.approx(1.0, abs=0.05)


def test_csf_rough_scale_errors_are_absorbed_by_cf(urban):
    T, depth, ground, rel = urban
    # A calibration 40 % off in scale: cf puts the cloud back to metres, the mask holds.
    r = csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR * 1.4, t_bar=T_BAR * 1.4, params=CSF_FAST)
    assert r.cf == pytest.approx(1.4, rel=0.05)
    assert iou(r.mask, ground) > 0.95


def test_csf_deterministic_and_guarded(urban):
    T, depth, ground, rel = urban
    a = csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR, params=CSF_FAST)
    b = csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR, params=CSF_FAST)
    np.testing.assert_array_equal(a.mask, b.mask)
    # Sky at the top (disparity ~0 -> km-far rough depth) and a few wild outliers.
    bad = rel.copy()
    bad[:40] = (0.0 - T_BAR) / S_BAR + 1e-4
    rng = np.random.default_rng(0)
    idx = rng.integers(0, bad.size, 200)
    bad.flat[idx] = bad.flat[idx] * rng.choice([1e-3, 50.0], 200)
    g = csf_ground_mask(bad, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR, params=CSF_FAST)
    assert g.cloth_shape[0] * g.cloth_shape[1] < 2 * a.cloth_shape[0] * a.cloth_shape[1]
    assert g.n_dropped > 0
    keep = np.ones_like(ground)
    keep[:40] = False
    assert iou(g.mask & keep, ground & keep) > 0.9
    with pytest.raises(GroundError, match="max_cloth_nodes"):
        csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR,
                        params=CSFParams(max_cloth_nodes=100))  # fmt: skip


def nodes(g):
    return g.cloth_shape[0] * g.cloth_shape[1]


@pytest.fixture(scope="module")
def shallow():
    """A flat-shallow-like view (62 m AGL, 30 deg below the horizon, range 50-250 m) over
    buildings: a footprint whose 1.5 m cloth has ~60k nodes."""
    cam = Camera.from_fov(72, 512, 256)  # CSF runs at 64x128: the cloth does not depend on it
    T = pose(30.0, heading=20.0, h=62.0)
    depth, ground = render(cam, T, city(2, n=80, extent=420, y0=20))
    return cam, T, depth, ground, (depth >= 50) & (depth <= 250)


def test_cloth_budget_bounds_the_cloth_whatever_the_prediction(shallow):
    # CSF's cost is cloth nodes x iterations: the -fast variants cap both, so a wide view or
    # a poor prediction's far values cannot inflate it (protocol 1.1's CSF: 57k-145k nodes).
    cam, T, depth, ground, inr = shallow
    good = ssi_prediction(depth, scale=S_BAR, shift=T_BAR)
    poor = ssi_prediction(depth, scale=S_BAR, shift=T_BAR, noise=0.002, smooth_noise=0.3, seed=1)
    far = good.copy()
    far[:60] *= 0.3  # the far rows' disparity cut: pushed up to twice as far (and below ground)
    unbounded = CSFParams(size=(64, 128))  # protocol 1.1's CSF of the -fast variants
    budget = CSF_FAST.cloth_budget
    assert CSF_FAST.iterations <= 30 and budget <= 6144
    for rel in (good, poor, far):
        kw = {"s_bar": S_BAR, "t_bar": T_BAR, "max_depth": 250.0}
        # Only the good prediction's unbounded mask is compared: the others' cloth size is
        # all that is asked (1 iteration, the seconds of the 500 spared).
        p = unbounded if rel is good else CSFParams(size=(64, 128), iterations=1)
        free = csf_ground_mask(rel, cam, T, 62.0, params=p, **kw)
        fast = csf_ground_mask(rel, cam, T, 62.0, params=CSF_FAST, **kw)
        assert nodes(free) > 8 * budget
        assert budget / 1.2 <= nodes(fast) <= budget
        assert fast.info["cloth_resolution"] > 1.5 and free.info["cloth_resolution"] == 1.5
        if rel is good:  # the coarser cloth still finds the ground (IoU 0.985 both)
            assert iou(fast.mask & inr, ground & inr) > 0.97
            assert (fast.mask == free.mask)[inr].mean() > 0.99


def test_cloth_budget_changes_nothing_where_the_cloth_fits(urban):
    import dataclasses

    T, depth, ground, rel = urban
    p = CSFParams(size=(64, 128))
    a = csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR, params=p)
    fits = csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR,
                           params=dataclasses.replace(p, cloth_budget=nodes(a)))  # fmt: skip
    np.testing.assert_array_equal(a.mask, fits.mask)
    assert fits.cloth_shape == a.cloth_shape and fits.info["cloth_resolution"] == 1.5
    quarter = csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR,
                              params=dataclasses.replace(p, cloth_budget=nodes(a) // 4))  # fmt: skip
    assert nodes(quarter) <= nodes(a) // 4 and quarter.info["cloth_resolution"] > 2.5
    # The bounded CSF of the -fast variants (30 iterations, time step 1) on this UAVid-like
    # frame, where its cloth fits the budget: the mask of the unbounded one, nearly.
    b = csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR, params=CSF_FAST)
    assert b.info["cloth_resolution"] == 1.5 and (a.mask == b.mask).mean() > 0.99


@settings(max_examples=200, deadline=None)
@given(sx=st.floats(1, 5000), sy=st.floats(1, 5000), budget=st.integers(36, 100_000))
def test_budget_resolution_is_just_coarse_enough(sx, sy, budget):
    from uavid3d.ground import _budget_resolution, _cloth_nodes

    span = np.array([sx, sy])
    r = _budget_resolution(span, CSFParams(cloth_budget=budget))
    assert _cloth_nodes(span, r) <= budget
    assert (r == 1.5) == (_cloth_nodes(span, 1.5) <= budget)
    if r > 1.5:  # not coarser than needed by more than one 5 % step
        assert _cloth_nodes(span, r / 1.05) > budget


def test_csf_openmp_runtime_is_limited_to_the_requested_threads():
    """CSF ships its own libgomp: the limit must reach that runtime (OMP_NUM_THREADS is not set
    by the library), or CSF runs on every core and its labels change between identical runs."""
    import threadpoolctl

    from uavid3d import ground

    def csf_threads():
        return {d["num_threads"] for d in threadpoolctl.threadpool_info()
                if d["user_api"] == "openmp" and "cloth_simulation_filter" in d["filepath"]}

    with ground._omp_limit(1):
        assert csf_threads() == {1}
    with ground._omp_limit(2):
        assert csf_threads() == {2}


def test_detrending_lets_csf_work_on_a_hillside():
    # Official CSF on inclined ground loses most of it (see detrend_terrain); CSF_DETREND
    # (tandepth-detrend) removes the quadratic trend of the lower envelope first. Both at 64x128.
    cam = Camera.from_fov(72, 512, 256)
    T = pose(45.0, heading=15.0, h=45.0)
    scene = city(2, n=60, extent=150, slope=(-0.22, 0.0))
    depth, ground = render(cam, T, scene)
    rel = ssi_prediction(depth, scale=S_BAR, shift=T_BAR)
    agl = 45.0 - float(scene.ground_z(0.0, 0.0))
    plain = csf_ground_mask(rel, cam, T, agl, s_bar=S_BAR, t_bar=T_BAR,
                            params=CSF_FAST)  # fmt: skip
    fixed = csf_ground_mask(rel, cam, T, agl, s_bar=S_BAR, t_bar=T_BAR, params=CSF_DETREND)
    print(
        f"hillside CSF IoU: paper (no detrend) {iou(plain.mask, ground):.3f}, "
        f"detrended {iou(fixed.mask, ground):.3f}"
    )
    assert ground.mean() < 0.95  # buildings in view
    assert iou(fixed.mask, ground) > 0.95
    assert iou(fixed.mask, ground) > iou(plain.mask, ground) + 0.05
    # The plain CSF limitation itself, on a tilted plane: it drops most of a 20 % slope.
    xy = np.random.default_rng(0).uniform(0, 200, (8000, 2))
    tilted = np.c_[xy, -0.2 * xy[:, 0]]
    assert run_csf(tilted, cloth_resolution=1.5, class_threshold=0.5).mean() < 0.5


def test_csf_refuses_a_view_above_the_horizon():
    T = pose(-5.0)
    rel = np.ones((CAM.height, CAM.width), np.float32)
    with pytest.raises(GroundError, match="horizon"):
        csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR)


def test_run_csf_plain_cloud():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (5000, 2))
    roof = (xy[:, 0] % 40 < 15) & (xy[:, 1] % 40 < 15)
    P = np.c_[xy, np.where(roof, 10.0, 0.0)]
    flag = run_csf(P, cloth_resolution=1.0, class_threshold=0.5)
    assert np.array_equal(flag, ~roof)


# -- normals -------------------------------------------------------------------------------------
def test_normals_select_horizontal_surfaces(urban):
    T, depth, ground, rel = urban
    m = normals_ground_mask(depth, CAM, T, max_angle_deg=20)
    # Every true ground pixel away from box edges is horizontal.
    assert (m & ground).sum() / ground.sum() > 0.9
    # Box walls are vertical: the normal mask and CSF together give the ground.
    s = csf_ground_mask(rel, CAM, T, 45.0, s_bar=S_BAR, t_bar=T_BAR, params=CSF_FAST)
    assert iou(m & s.mask, ground) > 0.9


def test_normals_from_disparity_equal_normals_from_depth(urban):
    # camera-height's sized path hands the rough disparity itself (no full-size reciprocals).
    T, depth, ground, rel = urban
    disp = (S_BAR * rel + T_BAR).astype(np.float32)
    disp[:5] = 0.0  # invalid: never ground
    d = np.where(disp > 0, 1.0 / np.where(disp > 0, disp, 1.0), 0.0)
    for size in ((64, 128), (128, 256), (CAM.height, CAM.width)):
        a = normals_ground_mask(d, CAM, T, size=size)
        b = normals_ground_mask(None, CAM, T, size=size, disparity=disp)
        assert (a == b).mean() > 0.999 and not b[:5].any()
        assert (b & ground).sum() > 0.5 * ground.sum()
