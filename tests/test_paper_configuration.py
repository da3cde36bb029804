"""``tandepth`` is the paper's configuration (full-resolution CSF, no detrend) and every
improvement has its own name: on an analytic 30 % slope, whose ground mask and depth are exact
closed forms, the paper's CSF drops most of the ground (the official CSF's known weakness on
inclined terrain) and ``tandepth-detrend`` keeps nearly all of it, with a lower AbsRel.

The pinned values were measured on this scene (deterministic: CSF on one thread, seeded noise):
ground kept 0.219 / AbsRel 0.0337 (paper) and 0.976 / 0.0155 (detrend; 0.964 / 0.0153 with
protocol 1.1's unbounded CSF); the tolerances are
wide enough for another CSF build, narrow enough to tell the two configurations apart."""

from __future__ import annotations

import numpy as np
import pytest

from uavid3d.bench.protocol import default_params, load_protocol
from uavid3d.camera import Camera, look_at
from uavid3d.geo.tiles import TileStore, WorldFrame
from uavid3d.ground import CSF_DETREND, CSF_FAST, CSFParams, csf_ground_mask
from uavid3d.scaling import Frame, get_method, method_info
from uavid3d.scaling.analytic import city, render, ssi_prediction

S, T = 0.013, 0.0021
CAL = {"format": "uavid3d-calibration", "scale": S, "shift": T}
RANGE = (30.0, 150.0)
AGL = 45.0


@pytest.fixture(scope="module")
def slope30(tmp_path_factory):
    """A 30 % slope (uphill in the view direction) with 60 boxes, seen from 45 m at 45 deg; the
    GDEM is a surface model on a 4.5 m grid (0.05 pts/m^2, the paper's density): ground, and
    box tops where boxes stand. The prediction is the exact disparity, affinely warped, with a
    3 % smooth warp and 1 % pixel noise (so which anchors the fit uses matters)."""
    cam = Camera.from_fov(72, 512, 256)
    scene = city(3, n=60, extent=150, y0=0, slope=(0.0, 0.3))
    C = np.array([0.0, -20.0, float(scene.ground_z(0, -20)) + AGL])
    p = np.radians(45)
    Tw = look_at(C, C + [0.05, np.cos(p), -np.sin(p)])
    depth, ground = render(cam, Tw, scene)
    X, Y = np.meshgrid(np.arange(-200, 200, 4.5), np.arange(-50, 350, 4.5))
    Z = scene.ground_z(X, Y)
    for b in scene.boxes:
        inside = (X >= b.x0) & (X <= b.x1) & (Y >= b.y0) & (Y <= b.y1)
        Z = np.where(inside, scene.ground_z((b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2) + b.height, Z)
    tiles = TileStore.write(tmp_path_factory.mktemp("t"), np.c_[X.ravel(), Y.ravel(), Z.ravel()],
                            frame=WorldFrame("EPSG:32632", (0.0, 0.0, 0.0), "EGM2008"),
                            tile_size=50.0)  # fmt: skip
    rel = ssi_prediction(depth, scale=S, shift=T, smooth_noise=0.03, noise=0.01, seed=1)
    return cam, Tw, depth, ground, rel, tiles


def _run(name, world):
    cam, Tw, depth, ground, rel, tiles = world
    m = get_method(name, calibration=CAL)
    r = m.recover(rel, Frame(cam, Tw, agl=AGL, depth_range=RANGE, tiles=tiles))
    assert r.ok and r.fallback is None, r.reason
    mask = csf_ground_mask(rel, cam, Tw, AGL, s_bar=S, t_bar=T, params=m.csf,
                           max_depth=RANGE[1]).mask  # fmt: skip
    kept = float((mask & ground).sum() / ground.sum())
    inr = (depth >= RANGE[0]) & (depth <= RANGE[1])
    d = np.clip(r.depth, *RANGE)
    return kept, float(np.mean(np.abs(d[inr] - depth[inr]) / depth[inr]))


def test_tandepth_is_the_paper_csf_and_detrend_the_improvement_on_a_30_percent_slope(slope30):
    assert get_method("tandepth", calibration=CAL).csf == CSFParams(size=None, detrend="none")
    kept_p, absrel_p = _run("tandepth", slope30)
    kept_d, absrel_d = _run("tandepth-detrend", slope30)
    print(f"30 % slope: paper CSF keeps {kept_p:.3f}, AbsRel {absrel_p:.4f}; "
          f"detrend keeps {kept_d:.3f}, AbsRel {absrel_d:.4f}")
    assert kept_p == pytest.approx(0.22, abs=0.08) and absrel_p == pytest.approx(0.034, abs=0.008)
    assert kept_d == pytest.approx(0.976, abs=0.03)
    assert absrel_d == pytest.approx(0.0155, abs=0.004)
    assert kept_d > kept_p + 0.5 and absrel_d < 0.7 * absrel_p


def test_each_variant_differs_from_the_paper_only_where_it_says():
    paper = get_method("tandepth", calibration=CAL)
    fast = get_method("tandepth-fast", calibration=CAL)
    det = get_method("tandepth-detrend", calibration=CAL)
    # The paper's CSF: the official module's time step and iterations, the cloth the cloud's
    # extent gives; the variants bound its cost (protocol 1.2) and say so in their parameters.
    assert (paper.csf.time_step, paper.csf.iterations, paper.csf.cloth_budget) == (0.65, 500, None)
    bounded = {"time_step": 1.0, "iterations": 30, "cloth_budget": 6144}
    assert fast.csf == CSF_FAST == CSFParams(size=(64, 128), **bounded)
    assert det.csf == CSF_DETREND == CSFParams(size=(64, 128), detrend="quadratic", **bounded)
    assert get_method("tandepth-robust", calibration=CAL).csf == CSF_DETREND
    for a, b in ((fast, paper), (det, paper)):
        pa, pb = a.params(), b.params()
        assert {k: v for k, v in pa.items() if k != "csf"} == {k: v for k, v in pb.items() if k != "csf"}
    assert get_method("camera-height", calibration=CAL).csf == CSFParams()
    assert get_method("camera-height-fast", calibration=CAL).csf == CSF_FAST
    assert get_method("camera-height-detrend", calibration=CAL).csf == CSF_DETREND
    # A dict overrides the variant's own defaults, not the paper's.
    assert get_method("tandepth-fast", calibration=CAL, csf={"detrend": "plane"}).csf == \
        CSFParams(size=(64, 128), detrend="plane", **bounded)


def test_variants_are_registered_with_their_facts_and_in_the_protocol():
    proto = load_protocol()
    for name, base in (("tandepth-fast", "tandepth"), ("tandepth-detrend", "tandepth"),
                       ("camera-height-fast", "camera-height"),
                       ("camera-height-detrend", "camera-height")):  # fmt: skip
        i, b = method_info(name), method_info(base)
        assert (i.offline, i.needs_tiles, i.needs_calibration, i.fallback) == (
            b.offline, b.needs_tiles, b.needs_calibration, b.fallback)
        assert proto.methods[name] == default_params(name)
    assert proto.methods["tandepth"]["csf"]["size"] is None
    assert proto.methods["tandepth"]["csf"]["detrend"] == "none"
