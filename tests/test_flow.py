"""Optical-flow triangulation (``flow-triangulation``, ``tandepth-flow``; the paper's Table II).

Truth, from weakest dependence to strongest: exact correspondences of known points in two known
cameras (the triangulation alone); a textured analytic scene (ray-cast depth, texture a closed
form of the world point, so both views are exact) through DIS flow; the tiny synthetic world
through ``uavid3d evaluate``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from uavid3d.camera import Camera, camera_center, look_at, transform_points
from uavid3d.scaling import Calibration, Frame, get_method, method_info
from uavid3d.scaling.analytic import city, pixel_points, render, ssi_prediction
from uavid3d.scaling.flow import flow_depth, triangulate_flow, triangulate_rays

H, W = 192, 384
CAM = Camera.from_fov(72, W, H)
SCALE, SHIFT = 0.02, 0.004  # of the relative prediction: SCALE * rel + SHIFT = 1 / depth


def _texture(P: np.ndarray, seed: int = 3) -> np.ndarray:
    """Grey value of world points (N, 3): a sum of plane waves, wavelengths 2-12 m."""
    rng = np.random.default_rng(seed)
    v = np.zeros(len(P))
    for _ in range(12):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        v += np.sin(P @ (d * 2 * np.pi / rng.uniform(2.0, 12.0)) + rng.uniform(0, 2 * np.pi))
    return np.clip(128 + 30 * v, 0, 255)


def _view(T, scene) -> tuple[np.ndarray, np.ndarray]:
    depth, _ = render(CAM, T, scene)
    img = np.zeros((H, W), np.uint8)
    img[depth > 0] = _texture(pixel_points(CAM, T, depth))
    return depth, img


@dataclass
class _Rec:
    frame_id: str
    sequence: str
    index: int
    camera: Camera
    cam_from_world: np.ndarray


class _Views:
    """What ``Frame.views`` needs: ``frames`` and ``load_rgb``."""

    def __init__(self, recs, images):
        self.frames, self._images = recs, images

    def load_rgb(self, frame_id):
        return self._images[frame_id]


@pytest.fixture(scope="module")
def pair():
    """Two frames 2.5 m apart along a forward flight at 45 m, over boxes on a plane."""
    scene = city(4, n=30, extent=150, y0=10)
    recs, images, depths = [], {}, {}
    for i in range(2):
        C = np.array([0.0, -40.0 + 2.5 * i, 45.0])
        T = look_at(C, C + [0.03, 1.0, -1.0])
        d, img = _view(T, scene)
        fid = f"s_{i:06d}"
        recs.append(_Rec(fid, "s", i, CAM, T))
        images[fid], depths[fid] = img, d
    return recs, _Views(recs, images), depths


def _frame(rec, views, depth, **kw):
    return Frame(rec.camera, rec.cam_from_world, agl=45.0, depth_range=(30.0, 150.0),
                 gt_depth=depth, frame_id=rec.frame_id, sequence=rec.sequence, index=rec.index,
                 views=views, **kw)  # fmt: skip


def _absrel(d, gt, m):
    return float(np.mean(np.abs(d[m] - gt[m]) / gt[m]))


def test_triangulation_round_trip_is_exact():
    """Known points projected into two known cameras triangulate back to themselves."""
    rng = np.random.default_rng(0)
    T1 = look_at(np.array([0.0, 0.0, 50.0]), np.array([0.0, 60.0, 0.0]))
    T2 = look_at(np.array([3.0, 1.5, 49.0]), np.array([1.0, 62.0, 0.0]))
    cam2 = Camera.from_params(300.0, 310.0, 160.0, 100.0, 320, 200)
    P = np.column_stack([rng.uniform(-30, 30, 500), rng.uniform(30, 120, 500),
                         rng.uniform(-5, 20, 500)])  # fmt: skip
    uv1 = CAM.project(transform_points(T1, P))
    uv2 = cam2.project(transform_points(T2, P))
    tri = triangulate_flow(CAM, T1, cam2, T2, uv1, uv2)
    np.testing.assert_allclose(tri["points"], P, atol=1e-7)
    np.testing.assert_allclose(tri["depth"], transform_points(T1, P)[:, 2], rtol=1e-10)
    np.testing.assert_allclose(tri["depth2"], transform_points(T2, P)[:, 2], rtol=1e-10)
    assert tri["reproj_px"].max() < 1e-6
    r1, r2 = P - camera_center(T1), P - camera_center(T2)
    cos = np.sum(r1 * r2, 1) / np.linalg.norm(r1, axis=1) / np.linalg.norm(r2, axis=1)
    np.testing.assert_allclose(tri["parallax_deg"], np.degrees(np.arccos(cos)), atol=1e-6)
    # Skew rays: the midpoint of the common perpendicular; parallel rays: NaN.
    o1, d1 = np.array([[0.0, 0, 0], [0, 0, 0]]), np.array([[1.0, 0, 0], [1, 0, 0]])
    o2, d2 = np.array([[2.0, -1, 1], [0, 1, 0]]), np.array([[0.0, 1, 0], [1, 0, 0]])
    lam1, lam2, mid = triangulate_rays(o1, d1, o2, d2)
    np.testing.assert_allclose([lam1[0], lam2[0]], [2.0, 1.0])
    np.testing.assert_allclose(mid[0], [2.0, 0.0, 0.5])
    assert np.isnan(lam1[1])


def test_flow_triangulation_recovers_metric_depth(pair):
    recs, views, depths = pair
    r0, r1 = recs
    fd = flow_depth(views.load_rgb(r0.frame_id), views.load_rgb(r1.frame_id), CAM,
                    r0.cam_from_world, CAM, r1.cam_from_world)  # fmt: skip
    gt = depths[r0.frame_id]
    m = fd.valid & (gt >= 30) & (gt <= 150)
    assert fd.coverage > 0.85, fd.info  # measured 0.93
    assert _absrel(fd.depth, gt, m) < 0.03  # measured 0.012
    assert fd.info["baseline_m"] == pytest.approx(2.5)
    # The method: dense (holes filled), flagged as depth-space, from the neighbour +1; the
    # last frame of the sequence takes -1.
    method = get_method("flow-triangulation")
    res = method.recover(np.zeros((H, W), np.float32), _frame(r0, views, gt))
    assert res.ok and res.space == "depth" and res.info["neighbour"] == r1.frame_id
    assert np.isfinite(res.depth).all() and (res.depth > 0).all()
    inr = (gt >= 30) & (gt <= 150)
    assert _absrel(np.clip(res.depth, 30, 150), gt, inr) < 0.04  # measured 0.017
    res1 = method.recover(None, _frame(r1, views, depths[r1.frame_id]))
    assert res1.ok and res1.info["neighbour"] == r0.frame_id


def test_flow_methods_without_a_neighbour(pair):
    recs, views, depths = pair
    r0 = recs[0]
    facts = {n: method_info(n) for n in ("flow-triangulation", "tandepth-flow")}
    facts = {n: (i.offline, i.needs_tiles, i.needs_calibration, i.fallback) for n, i in facts.items()}
    assert facts == {"flow-triangulation": (False, False, False, None),
                     "tandepth-flow": (False, False, True, "camera-height")}  # fmt: skip
    res = get_method("flow-triangulation").recover(None, _frame(r0, None, depths[r0.frame_id]))
    assert not res.ok and "Frame.views" in res.reason
    alone = _Views([r0], {r0.frame_id: views.load_rgb(r0.frame_id)})
    res = get_method("flow-triangulation").recover(None, _frame(r0, alone, depths[r0.frame_id]))
    assert not res.ok and "no neighbour" in res.reason
    # tandepth-flow falls back to its named fallback, and says why.
    rel = ssi_prediction(depths[r0.frame_id], scale=SCALE, shift=SHIFT)
    cal = Calibration(SCALE, SHIFT)
    res = get_method("tandepth-flow", calibration=cal, use_csf=False).recover(
        rel, _frame(r0, alone, depths[r0.frame_id]))  # fmt: skip
    assert res.ok and res.fallback.startswith("camera-height") and "no neighbour" in res.reason


@pytest.mark.parametrize("use_csf", [False, True])
def test_tandepth_flow_scales_like_the_reference_fit(pair, use_csf):
    """Flow anchors give the (s, t) that exact depth at the same anchors gives, and (without
    CSF, anchors everywhere) depth as good as the offline least-squares fit on all of the GT."""
    from uavid3d.align import lsq_scale_shift
    from uavid3d.scaling import frame_disparity

    recs, views, depths = pair
    r0 = recs[0]
    gt = depths[r0.frame_id]
    rel = ssi_prediction(gt, scale=SCALE, shift=SHIFT, noise=0.02, smooth_noise=0.03, seed=1)
    cal = Calibration(SCALE * 1.1, SHIFT * 0.8)  # a rough calibration, as for CSF
    method = get_method("tandepth-flow", calibration=cal, use_csf=use_csf)
    frame = _frame(r0, views, gt)
    res = method.recover(rel, frame)
    assert res.ok and res.fallback is None, res.reason
    idx, _, info = method.anchors(frame_disparity(rel, frame), frame)
    assert res.n_anchors == len(idx) > 1000
    assert not use_csf or info["n_ground"] < info["n_in_range"]
    x = rel.ravel()[idx].astype(np.float64)
    s0, t0 = lsq_scale_shift(x, 1.0 / gt.ravel()[idx], np.ones(len(idx), bool))
    inr = (gt >= 30) & (gt <= 150)
    ideal = np.clip(1.0 / (s0 * rel + t0), 30, 150)
    got = np.clip(res.depth, 30, 150)
    gap = float(np.mean(np.abs(got[inr] / ideal[inr] - 1)))
    a, a0 = _absrel(got, gt, inr), _absrel(ideal, gt, inr)
    assert gap < 0.015, gap  # measured 0.004 (no CSF), 0.002 (CSF)
    assert abs(a - a0) < 0.005, (a, a0)
    if not use_csf:
        ref = get_method("reference-lsq").recover(rel, frame)
        b = _absrel(np.clip(ref.depth, 30, 150), gt, inr)
        assert a < b + 0.005, (a, b)  # measured 0.0217 vs 0.0216


def test_evaluate_feeds_neighbours(tiny_world, tmp_path):
    """Through ``uavid3d evaluate`` on the tiny synthetic world: every frame has a neighbour,
    the triangulated depth is metric, and tandepth-flow is close to the reference fit."""
    from uavid3d.bench.calibrate import calibrate
    from uavid3d.bench.evaluate import evaluate

    gt, pred = tiny_world / "gt", tiny_world / "predictions" / "da-like"
    calibrate(gt, pred, tmp_path / "calib.json")
    s = evaluate(gt, pred, ["flow-triangulation", "tandepth-flow", "tandepth-flow:use_csf=false",
                            "reference-lsq"], tmp_path / "r", calibration=tmp_path / "calib.json",
                 error_maps=0)  # fmt: skip
    for sid, by in s.items():
        ft, ref = by["flow-triangulation"], by["reference-lsq"]
        assert ft["abs_rel"] < 0.12, (sid, ft["abs_rel"])  # measured 0.07 / 0.09 at 96x192
        for lab in ("flow-triangulation", "tandepth-flow", "tandepth-flow:use_csf=false"):
            e = by[lab]
            assert e["n_own"] == e["n_frames"] == 4 * (1 + (sid == "tiny-a")), (sid, lab, e)
        for lab in ("tandepth-flow", "tandepth-flow:use_csf=false"):
            # measured 0.052 / 0.047 (tiny-a), 0.068 / 0.053 (tiny-b); reference 0.024 / 0.032
            assert by[lab]["abs_rel"] < ref["abs_rel"] + 0.06, (sid, lab, by[lab]["abs_rel"])
