"""Scale-recovery methods: on an exactly affine-warped disparity each method recovers the GT to
float precision (the warp is the truth); fallbacks are named; refusals are clear; registry."""

from __future__ import annotations

import numpy as np
import pytest

from uavid3d.camera import Camera, look_at
from uavid3d.errors import InputError
from uavid3d.geo.tiles import TileStore, WorldFrame
from uavid3d.scaling import Frame, get_method, list_methods, parse_method_spec
from uavid3d.scaling.analytic import AnalyticScene, city, pixel_points, render, ssi_prediction

CAM = Camera.from_fov(72, 256, 128)
S, T = 0.013, 0.0021  # disp = S * rel + T
CAL = {"format": "uavid3d-calibration", "scale": S, "shift": T}
CAL_OFF = {"format": "uavid3d-calibration", "scale": S * 1.3, "shift": T * 0.5}
FR = WorldFrame("EPSG:32632", (0.0, 0.0, 0.0), "EGM2008")
RANGE = (30.0, 150.0)


def view(h=45.0, pitch=45.0, x=3.0, y=-2.0, z0=0.0):
    C = np.array([x, y, z0 + h])
    p = np.radians(pitch)
    return look_at(C, C + [0.1, np.cos(p), -np.sin(p)])


def max_rel_err(res, gt, rng=RANGE):
    m = (gt >= rng[0]) & (gt <= rng[1])
    return float(np.max(np.abs(res.depth[m] - gt[m]) / gt[m]))


@pytest.fixture(scope="module")
def slope_world(tmp_path_factory):
    """A 6 % slope seen from 45 m: exact depth, rel, and GDEM tiles whose points are the
    ground seen at the pixel centres (so every anchor carries its pixel's exact depth)."""
    scene = AnalyticScene(z0=0.0, slope=(0.01, 0.06))
    Tw = view(h=45.0)
    depth, ground = render(CAM, Tw, scene)
    pts = pixel_points(CAM, Tw, depth, ground)
    tiles = TileStore.write(tmp_path_factory.mktemp("t"), pts, frame=FR, tile_size=50.0)
    agl = 45.0 - float(scene.ground_z(3.0, -2.0))
    return Tw, depth, ssi_prediction(depth, scale=S, shift=T), tiles, agl


def test_reference_and_fixed_recover_exact_warp(slope_world):
    Tw, depth, rel, tiles, agl = slope_world
    f = Frame(CAM, Tw, agl=agl, depth_range=RANGE, gt_depth=depth)
    for name, kw in (("reference-lsq", {}), ("fixed", {"calibration": CAL})):
        r = get_method(name, **kw).recover(rel, f)
        assert r.ok and r.fallback is None
        assert r.scale == pytest.approx(S, rel=1e-6) and r.shift == pytest.approx(T, rel=1e-5)
        assert max_rel_err(r, depth) < 1e-6  # float32 rel and output
    # reference-median works in depth space: a pure scale of a relative depth.
    f2 = Frame(CAM, Tw, depth_range=RANGE, gt_depth=depth, kind="relative-depth")
    r = get_method("reference-median").recover((depth / 7.5).astype(np.float32), f2)
    assert r.scale == pytest.approx(7.5, rel=1e-6) and max_rel_err(r, depth) < 1e-6


def test_tandepth_recovers_exact_warp_on_a_slope(slope_world):
    Tw, depth, rel, tiles, agl = slope_world
    f = Frame(CAM, Tw, agl=agl, depth_range=RANGE, tiles=tiles)
    for name in ("tandepth", "tandepth-robust"):
        # A poor calibration only affects the CSF's rough scaling, not the result.
        r = get_method(name, calibration=CAL_OFF).recover(rel, f)
        assert r.ok and r.fallback is None, r.reason
        assert r.n_anchors > 1000
        assert max_rel_err(r, depth) < 2e-6, name  # float32 tiles and z-buffer
    # camera-height assumes flat ground: on a 6 % slope it is biased.
    ch = get_method("camera-height", calibration=CAL).recover(rel, f)
    assert ch.ok and max_rel_err(ch, depth) > 0.05


def test_camera_height_recovers_exact_warp_on_flat_ground():
    Tw = view(h=45.0)
    depth, _ = render(CAM, Tw, AnalyticScene())
    rel = ssi_prediction(depth, scale=S, shift=T)
    f = Frame(CAM, Tw, agl=45.0, depth_range=RANGE)
    r = get_method("camera-height", calibration=CAL_OFF).recover(rel, f)
    assert r.ok and r.fallback is None
    assert max_rel_err(r, depth) < 1e-6
    # Roll and heading change nothing for an exact h*.
    Tr = look_at([3, -2, 45.0], [40, 40, 0.0], up=(0.2, 0, 1))
    depth_r, _ = render(CAM, Tr, AnalyticScene())
    r = get_method("camera-height", calibration=CAL).recover(
        ssi_prediction(depth_r, scale=S, shift=T), Frame(CAM, Tr, agl=45.0, depth_range=RANGE)
    )
    assert max_rel_err(r, depth_r) < 1e-6


def city_world(tmp_path):
    """Buildings on flat ground seen from 45 m, GDEM points on the ground under everything (a
    DTM): (Tw, depth, ground, tiles, rel)."""
    scene = city(3, n=40, extent=150, y0=20)
    Tw = view(h=45.0)
    depth, ground = render(CAM, Tw, scene)
    rng = np.random.default_rng(0)
    xy = rng.uniform([-300, -50], [300, 300], (200_000, 2))
    tiles = TileStore.write(tmp_path, np.c_[xy, np.zeros(len(xy))], frame=FR)
    return Tw, depth, ground, tiles, ssi_prediction(depth, scale=S, shift=T)


def test_methods_with_boxes_stay_exact_where_csf_removes_them(tmp_path):
    # Buildings on flat ground; GDEM points on the ground under everything (a DTM): the
    # projector's occlusion test and the CSF mask must keep roof pixels out of the fit.
    Tw, depth, ground, tiles, rel = city_world(tmp_path)
    f = Frame(CAM, Tw, agl=45.0, depth_range=RANGE, tiles=tiles)
    with_csf = get_method("tandepth", calibration=CAL).recover(rel, f)
    no_csf = get_method("tandepth", calibration=CAL, use_csf=False).recover(rel, f)
    ch = get_method("camera-height", calibration=CAL).recover(rel, f)
    # Anchors sit at sub-pixel positions and CSF keeps a few roof-edge pixels, so not
    # float-exact, but close; without CSF the occluded ground behind buildings leaks in.
    e_csf, e_no = max_rel_err(with_csf, depth), max_rel_err(no_csf, depth)
    assert e_csf < 2e-3 and ch.ok and max_rel_err(ch, depth) < 1e-3
    assert e_no > 3 * e_csf


def test_fallbacks_are_named_and_failures_counted(slope_world):
    Tw, depth, rel, tiles, agl = slope_world
    no_tiles = Frame(CAM, Tw, agl=agl, depth_range=RANGE)
    r = get_method("tandepth", calibration=CAL).recover(rel, no_tiles)
    assert r.ok and r.fallback == "camera-height" and "no GDEM tiles" in r.reason
    r = get_method("tandepth", calibration=CAL, min_anchors=10**9).recover(
        rel, Frame(CAM, Tw, agl=agl, depth_range=RANGE, tiles=tiles)
    )
    assert r.fallback == "camera-height" and "anchors" in r.reason
    # No AGL anywhere: tandepth cannot run its CSF, camera-height cannot build h*: fixed.
    r = get_method("tandepth", calibration=CAL).recover(rel, Frame(CAM, Tw, depth_range=RANGE))
    assert r.ok and r.fallback == "camera-height>fixed" and "no AGL" in r.reason
    r = get_method("tandepth", calibration=CAL, fallback=None).recover(rel, no_tiles)
    assert not r.ok and r.depth is None and r.fallback is None


def test_robust_variant_survives_a_failed_segmentation(slope_world):
    Tw, depth, rel, tiles, agl = slope_world
    f = Frame(CAM, Tw, agl=agl, depth_range=RANGE, tiles=tiles)
    broken = {"max_cloth_nodes": 1}  # CSF refuses: the segmentation fails
    r = get_method("tandepth", calibration=CAL, csf=broken).recover(rel, f)
    # The chain tandepth -> camera-height (needs the CSF too) -> fixed, all named.
    assert r.fallback == "camera-height>fixed" and "fell back to camera-height" in r.reason
    r = get_method("tandepth-robust", calibration=CAL, csf=broken).recover(rel, f)
    assert r.ok and r.fallback == "unmasked-anchors" and "robust fit on all" in r.reason
    assert max_rel_err(r, depth) < 2e-6


def test_agl_from_tiles_when_the_frame_has_none(tmp_path):
    # Without frame.agl, AGL comes from the GDEM below the camera (needs grid.npz: via prepare),
    # covered in test_gdem; here the method must at least not invent one.
    Tw = view()
    depth, _ = render(CAM, Tw, AnalyticScene())
    rel = ssi_prediction(depth, scale=S, shift=T)
    r = get_method("camera-height", calibration=CAL, fallback=None).recover(
        rel, Frame(CAM, Tw, depth_range=RANGE)
    )
    assert not r.ok and "no AGL" in r.reason


def test_temporal_smoothing_is_exact_on_a_consistent_video(slope_world):
    Tw, depth, rel, tiles, agl = slope_world
    m = get_method("tandepth-temporal", calibration=CAL, alpha=0.3)
    for i in range(4):
        # Each frame normalised differently (as SSI models do): the smoothing must undo it.
        a, b = 1.0 + 0.3 * i, -0.2 * i
        f = Frame(CAM, Tw, agl=agl, depth_range=RANGE, tiles=tiles, sequence="s", index=i)
        r = m.recover(rel * a + b, f)
        assert r.ok and max_rel_err(r, depth) < 2e-6
    # Noisy per-frame fits are damped: EMA of a jump.
    r_raw = get_method("tandepth", calibration=CAL).recover(rel, f)
    assert r_raw.ok


def test_refusals_and_registry():
    assert {"reference-median", "reference-lsq", "fixed", "camera-height", "tandepth",
            "tandepth-robust", "temporal", "tandepth-temporal"} <= set(list_methods())  # fmt: skip
    with pytest.raises(InputError, match="uavid3d calibrate"):
        get_method("fixed")
    with pytest.raises(InputError, match="uavid3d calibrate"):
        get_method("tandepth")
    with pytest.raises(InputError, match="not found"):
        get_method("fixed", calibration="/no/such/calib.json")
    with pytest.raises(InputError, match="unknown scaling method"):
        get_method("nope")
    with pytest.raises(InputError, match="no parameter"):
        get_method("reference-lsq", bogus=1)
    with pytest.raises(InputError, match="gt_depth"):
        get_method("reference-lsq").recover(np.ones((4, 4)), Frame(CAM, np.eye(4)))
    assert parse_method_spec("tandepth:csf.size=full,min_anchors=20") == (
        "tandepth",
        {"csf": {"size": "full"}, "min_anchors": 20},
    )
    m = get_method("tandepth", calibration=CAL, csf={"size": "full"})
    assert m.csf.size is None and m.params()["csf"]["size"] is None


def test_nonpositive_disparity_policy():
    Tw = view()
    depth, _ = render(CAM, Tw, AnalyticScene())
    rel = ssi_prediction(depth, scale=S, shift=T)
    rel[:5] = -1e3  # aligned disparity < 0
    r = get_method("fixed", calibration=CAL).recover(rel, Frame(CAM, Tw, depth_range=RANGE))
    assert np.all(r.depth[:5] == RANGE[1]) and np.all(np.isfinite(r.depth))


def test_none_keeps_metric_predictions_and_refuses_relative_ones():
    from uavid3d.scaling import method_info

    assert method_info("none") == method_info("none").__class__("none", False, False, False, None)
    cam = Camera.from_fov(60.0, 64, 32)
    pred = np.linspace(10, 200, 64 * 32, dtype=np.float32).reshape(32, 64)
    pred[0, :3] = [0.0, np.nan, -5.0]
    fr = Frame(cam, np.eye(4), depth_range=(30.0, 150.0), kind="metric-depth")
    res = get_method("none").recover(pred, fr)
    assert res.ok and res.fallback is None and (res.scale, res.shift) == (1.0, 0.0)
    assert np.array_equal(res.depth[1:], pred[1:]) and list(res.depth[0, :3]) == [150.0] * 3
    with pytest.raises(InputError, match="metric-depth predictions only"):
        get_method("none").recover(pred, Frame(cam, np.eye(4), kind="relative-disparity"))


def test_semantic_ground_replaces_csf_and_labels_decide(tmp_path):
    """Table III's semantic row: with ``semantic=True`` the ground is the frame's Road + Low
    vegetation labels instead of CSF. Labels drawn from the renderer's exact ground mask give an
    exact fit on a city; labels that call the roofs road pull the fit off; no labels: fallback."""
    from uavid3d.store.semantic import CLASSES

    Tw, depth, ground, tiles, rel = city_world(tmp_path)
    road, building = CLASSES.index("road"), CLASSES.index("building")
    truth = np.where(ground, road, building).astype(np.uint8)
    wrong = np.full(ground.shape, road, np.uint8)  # everything "road": roofs leak in
    for name in ("tandepth", "camera-height"):
        m = get_method(name, calibration=CAL, semantic=True)
        good = m.recover(rel, Frame(CAM, Tw, agl=45.0, depth_range=RANGE, tiles=tiles, semantic=truth))
        assert good.ok and good.fallback is None and max_rel_err(good, depth) < 2e-3, name
        bad = m.recover(rel, Frame(CAM, Tw, agl=45.0, depth_range=RANGE, tiles=tiles, semantic=wrong))
        assert bad.fallback is None and max_rel_err(bad, depth) > 3 * max_rel_err(good, depth), name
        none = m.recover(rel, Frame(CAM, Tw, agl=45.0, depth_range=RANGE, tiles=tiles))
        assert none.fallback is not None and "no semantic labels" in none.reason, name


def test_camera_height_fit_is_least_squares_on_its_ground_in_range(tmp_path):
    # The fit runs on the anchors alone (not the full arrays): the same least squares, exactly.
    from uavid3d.align import lsq_scale_shift
    from uavid3d.ground import flat_ground_disparity
    from uavid3d.scaling.base import frame_disparity
    from uavid3d.scaling.common import in_range

    Tw, depth, ground, tiles, _ = city_world(tmp_path)
    rel = ssi_prediction(depth, scale=S, shift=T, noise=0.01, seed=2)  # not an exact fit
    for name in ("camera-height", "camera-height-fast"):
        m = get_method(name, calibration=CAL_OFF)
        f = Frame(CAM, Tw, agl=45.0, depth_range=RANGE)
        r = m.recover(rel, f)
        hs = flat_ground_disparity(CAM, Tw, 45.0)
        with np.errstate(divide="ignore"):
            mask = m.ground(frame_disparity(rel, f), f, 45.0) & (hs > 0) & in_range(1 / hs, RANGE)
        s, t = lsq_scale_shift(rel, hs, mask)
        assert r.ok and r.fallback is None and r.n_anchors == int(mask.sum()) > 1000
        assert (r.scale, r.shift) == (s, t)


# -- the protocol's disparity -> depth policy ----------------------------------------------------
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from uavid3d.scaling import aligned_to_depth  # noqa: E402


@settings(max_examples=200, deadline=None)
@given(d=hnp.arrays(np.float32, st.integers(1, 64),
                    elements=st.floats(width=32, allow_nan=True, allow_infinity=True,
                                       allow_subnormal=True)),
       max_depth=st.floats(1.0, 1e4))
def test_aligned_to_depth_float32_is_the_float64_policy(d, max_depth):
    """A float32 disparity is inverted in float32: bit for bit what the float64 policy
    (1 / d rounded to float32 where d > 0, else max_depth) gives, subnormals and NaN included."""
    got = aligned_to_depth(d, max_depth)
    d64 = d.astype(np.float64)
    with np.errstate(divide="ignore", over="ignore"):
        want = np.where(d64 > 0, 1.0 / np.where(d64 > 0, d64, 1.0), max_depth).astype(np.float32)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))
    # and the float64 input path gives the same
    np.testing.assert_array_equal(aligned_to_depth(d64, max_depth).view(np.uint32), want.view(np.uint32))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), holes=st.floats(0.0, 0.5), lo=st.floats(0.0, 40.0))
def test_reference_methods_fit_the_valid_pixels_of_the_whole_frame(seed, holes, lo):
    """reference-lsq / -median gather the frame's valid GT pixels once (shared with the scorer):
    the same (s, t, n) as the fits on the whole frames with the valid mask, to the bit."""
    from uavid3d.align import lsq_scale_shift, median_scale
    from uavid3d.metrics import valid_mask

    rng = np.random.default_rng(seed)
    gt = rng.uniform(5.0, 200.0, (CAM.height, CAM.width))
    gt[rng.random(gt.shape) < holes] = 0.0
    gt[rng.random(gt.shape) < 0.01] = np.nan
    rel = (rng.uniform(0.5, 2.0) / np.where(gt > 0, gt, 50.0) + rng.normal(0, 1e-3, gt.shape)).astype(np.float32)
    rel[rng.random(gt.shape) < 0.02] = np.nan
    rng_ = (lo, lo + 110.0)
    fr = Frame(CAM, view(), agl=45.0, depth_range=rng_, gt_depth=gt, kind="relative-disparity")
    m = valid_mask(gt, min_depth=rng_[0], max_depth=rng_[1])
    y = np.where(m, 1.0 / np.where(m, gt, 1.0), np.nan)
    r = get_method("reference-lsq").recover(rel, fr)
    assert (r.scale, r.shift, r.n_anchors) == (*lsq_scale_shift(rel, y, m), int(np.count_nonzero(m & np.isfinite(rel))))
    with np.errstate(divide="ignore", invalid="ignore"):
        pred = np.where(np.isfinite(rel) & (rel > 0), 1.0 / rel, np.nan)
    r = get_method("reference-median").recover(rel, fr)
    assert (r.scale, r.n_anchors) == (median_scale(pred, gt, m), int(np.count_nonzero(m & np.isfinite(pred))))
