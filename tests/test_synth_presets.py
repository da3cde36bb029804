"""The four paper-like presets render what they promise (terrain relief, depths inside the
evaluation range, AGL, a lake where there is one), and COLMAP reconstructs a flat-urban
sequence with the GT's relative rotations (slow)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from uavid3d.camera import pose_angles

PAPER_PRESETS = ["flat-urban", "hilly-mixed", "flat-shallow", "hilly-lake"]


@pytest.fixture(scope="module", params=PAPER_PRESETS)
def rendered(request):
    from uavid3d.synth import PRESETS, build_world
    from uavid3d.synth.flight import camera_poses, make_camera
    from uavid3d.synth.render import Renderer

    p = PRESETS[request.param].with_overrides(size=(48, 96), frames=9)
    w = build_world(p, int(os.environ.get("UAVID3D_SYNTH_SEED", "11")))
    cam = make_camera(p.camera)
    r = Renderer(w)
    out = []
    for s in p.sequences:
        tr = camera_poses(w, s)
        for i in (0, 4, 8):
            out.append((s, tr["agl"][i], tr["poses"][i], r.render(cam, tr["poses"][i])))
    return p, w, out


def _slope_deg(w, area):
    t = w.terrain
    gy, gx = np.gradient(t.H, t.step)
    X, Y = np.meshgrid(t.x0 + t.step * np.arange(t.nx), t.y0 + t.step * np.arange(t.ny))
    inside = area.contains(X, Y)
    return np.degrees(np.arctan(np.hypot(gx, gy)[inside]))


def test_preset_geometry(rendered):
    p, w, frames = rendered
    lo, hi = p.depth_range
    slope = np.percentile(_slope_deg(w, w.area("a")), 95)
    if p.name.startswith("hilly"):
        assert 8 < slope < 25, slope  # the paper's hilly scenes: slopes of 10-20 deg
    else:
        assert slope < 4, slope
    in_range = []
    for s, agl, T, fr in frames:
        ang = pose_angles(T)
        assert abs(ang["pitch"] - s.pitch_deg) < 2
        assert 18 < agl < 75
        d = fr.depth
        assert np.mean(d > 0) > 0.97  # oblique views of a large world: (almost) no sky
        in_range.append(np.mean((d >= lo) & (d <= hi)))
    assert np.mean(in_range) > 0.75, in_range
    med = np.median(np.concatenate([f.depth[f.depth > 0] for *_, f in frames]))
    assert lo < med < hi
    if p.name == "flat-shallow":
        assert med > 80  # shallow pitch: the long-range scene
    mats = np.concatenate([f.material.ravel() for *_, f in frames])
    from uavid3d.synth import materials as M

    if p.name == "hilly-lake":  # the lake is in area a
        wet = [np.mean(f.material == M.WATER) for s, *_, f in frames if s.area == "a"]
        assert np.mean(wet) > 0.02, wet
    if p.name == "flat-urban":
        assert np.mean(np.isin(mats, M.BUILDING)) > 0.05


@pytest.mark.slow
def test_pycolmap_reconstructs_flat_urban_with_gt_rotations(tmp_path):
    """Sequential matching + incremental mapping with defaults on a 20-frame flat-urban
    sequence (256x512): >= 95 % registered, and the reconstruction's relative rotations match
    the GT poses (scale- and frame-free, so no alignment is needed)."""
    pycolmap = pytest.importorskip("pycolmap")
    import cv2

    from uavid3d.synth import PRESETS, build_world
    from uavid3d.synth.flight import camera_poses, make_camera
    from uavid3d.synth.render import Renderer

    p = PRESETS["flat-urban"].with_overrides(size=(256, 512), frames=20)
    w = build_world(p, 5)
    cam = make_camera(p.camera)
    r = Renderer(w)
    tr = camera_poses(w, p.sequences[0])
    img = tmp_path / "images"
    img.mkdir()
    for i, T in enumerate(tr["poses"]):
        fr = r.render(cam, T, noise_key=("seq1", i))
        cv2.imwrite(str(img / f"{i:06d}.png"), cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR))
    db = tmp_path / "db.db"
    pycolmap.extract_features(db, img, camera_mode=pycolmap.CameraMode.SINGLE)
    pycolmap.match_sequential(
        db, pairing_options=pycolmap.SequentialPairingOptions(loop_detection=False)
    )
    maps = pycolmap.incremental_mapping(db, img, tmp_path / "sparse")
    best = max(maps.values(), key=lambda m: m.num_reg_images())
    assert best.num_reg_images() >= 19
    assert best.compute_mean_reprojection_error() < 1.0
    Rs = {}
    for im in best.images.values():
        if im.has_pose:
            Rs[int(im.name[:6])] = np.asarray(im.cam_from_world().rotation.matrix())
    errs = []
    ks = sorted(Rs)
    for a, b in zip(ks[:-1], ks[1:], strict=True):
        rel_c = Rs[b] @ Rs[a].T
        rel_g = tr["poses"][b][:3, :3] @ tr["poses"][a][:3, :3].T
        c = (np.trace(rel_c.T @ rel_g) - 1) / 2
        errs.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
    assert np.median(errs) < 0.3, errs
