"""The georeg stage's final gauge (georeg_gauge.joint_gauge): the similarity of the whole model
from the GCPs and the LiDAR together, against the truth of a UAV-like scene made here (a flight
40 m over ground with flat-roofed blocks; the LiDAR samples that surface exactly), and kept out
where the LiDAR disagrees with the GCPs."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from test_build_support import synthetic_reconstruction

from uavid3d.builder.georeg_gauge import joint_gauge
from uavid3d.builder.georeg_qa import QaInputs
from uavid3d.builder.icp import lidar_normals, pycolmap_sim3, sim3_matrix

F, CX, CY = 300.0, 160.0, 120.0  # synthetic_reconstruction's PINHOLE camera, 320x240
BLOCKS = [(-20.0, -10.0, 12.0, 10.0, 9.0), (15.0, 8.0, 10.0, 14.0, 14.0), (2.0, -22.0, 16.0, 8.0, 6.0)]
CONF = {"refine_sigma_lidar_m": 0.1, "refine_voxel_m": 1.0, "refine_dists_m": [2.0, 1.0, 0.5],
        "gauge_min_sigma_px": 0.3, "gauge_iterations": 15, "gauge_tukey": 3.0, "gauge_chi2_p": 0.99}  # fmt: skip


def _height(xy: np.ndarray) -> np.ndarray:
    z = np.zeros(len(xy))
    for x, y, w, d, h in BLOCKS:
        z[(np.abs(xy[:, 0] - x) < w / 2) & (np.abs(xy[:, 1] - y) < d / 2)] = h
    return z


def _surface(rng, n: int) -> np.ndarray:
    """Points on the ground, the roofs and the walls of the blocks."""
    xy = rng.uniform(-45, 45, (n, 2))
    pts = [np.c_[xy, _height(xy)]]
    for x, y, w, d, h in BLOCKS:  # walls: a scan samples them sparsely
        t, z = rng.uniform(-0.5, 0.5, n // 40), rng.uniform(0, h, n // 40)
        pts += [np.c_[x + t * w, np.full_like(t, y - d / 2), z], np.c_[np.full_like(t, x + w / 2), y + t * d, z]]
    return np.concatenate(pts)


def _scene(seed: int):
    """(rec, views, lidar): 12 cameras on two passes 40 m up, looking down 20 deg forward; the
    model's points on the surface (0.05 m noise); 5 GCPs on the ground seen at 0.7 px noise."""
    rng = np.random.default_rng(seed)
    rec = synthetic_reconstruction(12, 1500, seed=seed)
    ids = sorted(rec.reg_image_ids())
    down = Rotation.from_euler("x", 180 - 20, degrees=True).as_matrix().T  # camera z down, tilted
    poses = {}
    for k, iid in enumerate(ids):
        C = np.array([-30.0 + 12.0 * (k % 6), -12.0 if k < 6 else 12.0, 40.0]) + rng.normal(0, 0.5, 3)
        R = (Rotation.from_euler("z", rng.normal(0, 3), degrees=True).as_matrix() @ down).T
        poses[iid] = (R, -R @ C)
        im = rec.images[iid]
        rec.frames[im.frame_id].set_cam_from_world(im.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ C))
    for pid, xyz in zip(sorted(rec.points3D), _surface(rng, 4000)[rng.choice(4000, len(rec.points3D), replace=False)],
                        strict=False):  # fmt: skip
        rec.points3D[pid].xyz = xyz + rng.normal(0, 0.05, 3)
    g = np.c_[rng.uniform(-35, 35, (60, 2)), np.zeros(60)] + [0.0, 15.0, 0.0]
    views = []
    for X in g[_height(g) == 0]:  # the first 5 ground points seen from 3 frames or more
        seen = []
        for iid, (R, t) in poses.items():
            p = R @ X + t
            uv = np.array([F * p[0] / p[2] + CX, F * p[1] / p[2] + CY])
            if p[2] > 0 and 5 < uv[0] < 315 and 5 < uv[1] < 235:
                seen.append((uv + rng.normal(0, 0.7, 2), iid, X))
        if len(seen) >= 3:
            views += seen
        if len({tuple(v[2]) for v in views}) == 5:
            break
    return rec, views, _surface(rng, 120_000)


def _centres(rec) -> np.ndarray:
    return np.array([rec.images[i].projection_center() for i in sorted(rec.reg_image_ids())])


def _gcp_only(rec, views) -> np.ndarray:
    """Camera centres after the similarity that fits the GCP observations alone (scipy, its own
    projection): what the gauge is without the LiDAR."""
    cams = {iid: (rec.images[iid].cam_from_world().rotation.matrix(), np.asarray(rec.images[iid].cam_from_world().translation))
            for _, iid, _ in views}  # fmt: skip
    c = np.mean([X for _, _, X in views], axis=0)

    def res(x):  # the model moved by S(x) about c = each GCP moved by S^-1
        R, s = Rotation.from_rotvec(x[:3]).as_matrix(), np.exp(x[6])
        out = []
        for uv, iid, X in views:
            Rc, tc = cams[iid]
            p = Rc @ ((X - c - x[3:6]) @ R / s + c) + tc
            out.append([F * p[0] / p[2] + CX - uv[0], F * p[1] / p[2] + CY - uv[1]])
        return np.ravel(out)

    x = least_squares(res, np.zeros(7), x_scale=1e-3).x
    R, s = Rotation.from_rotvec(x[:3]).as_matrix(), np.exp(x[6])
    return s * (_centres(rec) - c) @ R.T + c + x[3:6]


def _inputs(rec, views, lidar) -> QaInputs:
    gcps = {}
    for uv, iid, X in views:
        gcps.setdefault(f"g{tuple(X)}", []).append((uv, iid, X))
    return QaInputs(lidar, lidar_normals(lidar), cKDTree(lidar), gcps, {}, np.array(sorted(rec.points3D)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_lidar_and_the_gcps_together_hold_the_model_better_than_the_gcps(seed):
    """The model's gauge off by a similarity (0.15-0.2 m, 1.5 mrad, +0.3 %): the joint gauge
    brings the cameras back to the truth better than the GCPs alone can (0.7 px noise, five
    GCPs on flat ground, which leave the scale and the tilt loose), consistent with them (a
    GCP chi-square rise within the bound)."""
    rec, views, lidar = _scene(seed)
    truth = _centres(rec)
    off = sim3_matrix(1.003, Rotation.from_rotvec([0.0015, -0.001, 0.0005]).as_matrix(), np.array([0.15, -0.1, 0.2]))
    rec.transform(pycolmap_sim3(off))
    err_gcp = np.median(np.linalg.norm(_gcp_only(rec, views) - truth, axis=1))
    rep = joint_gauge(rec, _inputs(rec, views, lidar), CONF)
    err = np.linalg.norm(_centres(rec) - truth, axis=1)
    assert rep["ran"] and rep["accepted"] and rep["gcp_chi2_rise"] <= rep["gcp_chi2_limit"], rep
    # Measured over seeds 0-7: 0.036-0.071 m joint, 0.12-0.39 m from the GCPs alone.
    assert np.median(err) < 0.08 and np.median(err) < 0.6 * err_gcp, (np.median(err), err_gcp)
    assert abs(np.median((_centres(rec) - truth)[:, 2])) < 0.06  # ground and roofs: the height


def test_a_lidar_that_disagrees_with_the_gcps_is_kept_out():
    """The LiDAR 0.6 m too high (a datum error): pulling the model onto it would raise the GCP
    chi-square far past the bound, so the model stays exactly where the GCPs hold it."""
    rec, views, lidar = _scene(0)
    before = _centres(rec)
    rep = joint_gauge(rec, _inputs(rec, views, lidar + [0.0, 0.0, 0.6]), CONF)
    assert rep["ran"] and not rep["accepted"] and rep["gcp_chi2_rise"] > rep["gcp_chi2_limit"], rep
    assert "kept the GCP-held gauge" in rep["why"]
    np.testing.assert_array_equal(_centres(rec), before)


def test_the_gauge_needs_three_gcps():
    rec, views, lidar = _scene(0)
    gx = sorted({tuple(v[2]) for v in views})[:2]
    two = [v for v in views if tuple(v[2]) in gx]
    before = _centres(rec)
    rep = joint_gauge(rec, _inputs(rec, two, lidar), CONF)
    assert not rep["ran"] and "2 GCPs" in rep["why"]
    np.testing.assert_array_equal(_centres(rec), before)


def test_a_recipe_asks_for_the_joint_gauge_and_the_report_says_what_it_did(tiny_reference, tiny_recipe, tmp_path):
    """``georef.gauge: joint`` on the real tiny-a build (its SfM, GCPs and LiDAR): the georeg
    stage runs the joint gauge after the GCP adjustment and reports it in ``qa.gauge``; the
    cameras then sit where the default build's are, moved by the reported shift or not at all."""
    import dataclasses
    import json

    from uavid3d.builder.georeg import main
    from uavid3d.builder.stages import _georeg_conf

    wd, _ = tiny_reference
    ref = wd / "build" / "tiny-a"
    recipe = dataclasses.replace(tiny_recipe, georef=dataclasses.replace(tiny_recipe.georef, gauge="joint"))
    conf = _georeg_conf(recipe)
    assert conf["gauge"] == "joint" and _georeg_conf(tiny_recipe)["gauge"] == "gcp"
    main(conf, recipe, ref / "frames", ref / "sfm", tmp_path / "georeg")
    qa = json.loads((tmp_path / "georeg" / "georeg.json").read_text())["qa"]
    default = json.loads((ref / "georeg" / "georeg.json").read_text())["qa"]
    g = qa["gauge"]
    assert default["gauge"] == {"ran": False, "why": "gauge: gcp"}
    assert g["ran"] and g["gcps"] >= 3 and g["gcp_chi2_limit"] == pytest.approx(18.475, abs=1e-3), g
    a, b = (pycolmap.Reconstruction(str(p / "model")) for p in (tmp_path / "georeg", ref / "georeg"))
    moved = np.linalg.norm(_centres(a) - _centres(b), axis=1)
    if g["accepted"]:
        assert np.median(moved) == pytest.approx(g["camera_shift_median_m"], abs=1e-6)
    else:
        assert moved.max() < 1e-9 and "kept the GCP-held gauge" in g["why"]
