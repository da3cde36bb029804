"""Dense MVS stage: COLMAP array format, the MVS pixel convention through pycolmap's real
``stereo_fusion``, the CPU plane sweep end to end on a rendered toy city, back-end choice,
LiDAR roof check. Real components throughout (pycolmap, open3d, laspy); seeded."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pycolmap
import pytest

from uavid3d.camera import Camera, look_at
from uavid3d.errors import InputError
from uavid3d.mvs import colmap_io, testing
from uavid3d.mvs.dense import _fusion_cache, clean_cloud, fuse, prepare_fusion_maps, upsample_depth
from uavid3d.mvs.geometry import normals_from_depth
from uavid3d.mvs.planesweep import SweepParams, View, sweep_view
from uavid3d.mvs.qa import depth_vs_gt, lidar_check, read_lidar_points
from uavid3d.mvs.stage import CONFS, depth_relpath, main, resolve_conf
from uavid3d.mvs.views import select_sources
from uavid3d.project import project_points


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """Flat toy city, 8 frames at 160x320 (about 3 s to render)."""
    root = tmp_path_factory.mktemp("toy")
    scene, names, gt = testing.build(root, "flat", n_frames=8, size=(160, 320), seed=3,
                                     altitude=60.0, pitch_deg=40.0, step=3.0)  # fmt: skip
    return root, scene, names, gt


# -- COLMAP dense array format ----------------------------------------------------------------
def test_array_format_matches_colmap_layout(tmp_path):
    """Header "W&H&C&" then float32 with element (row, col, c) at c*W*H + row*W + col
    (colmap/src/colmap/mvs/mat.h)."""
    H, W, C = 2, 3, 2
    a = np.arange(H * W * C, dtype=np.float32).reshape(H, W, C)
    p = tmp_path / "x.bin"
    colmap_io.write_array(p, a)
    raw = p.read_bytes()
    assert raw.startswith(b"3&2&2&")
    data = np.frombuffer(raw[len(b"3&2&2&"):], dtype="<f4")
    for r in range(H):
        for c in range(W):
            for s in range(C):
                assert data[s * W * H + r * W + c] == a[r, c, s]
    np.testing.assert_array_equal(colmap_io.read_array(p), a)
    d = np.random.default_rng(0).random((5, 7)).astype(np.float32)
    colmap_io.write_array(tmp_path / "d.bin", d)
    np.testing.assert_array_equal(colmap_io.read_array(tmp_path / "d.bin"), d)
    (tmp_path / "bad.bin").write_bytes(b"3&2&9&" + b"\0" * 8)
    with pytest.raises(InputError, match="bad.bin"):
        colmap_io.read_array(tmp_path / "bad.bin")


# -- geometry ----------------------------------------------------------------------------------
def _plane_depth(cam: Camera, T, n_world, d_world, u=None, v=None):
    """z-depth of the plane n.X = d at pixel coordinates (u, v) (default: pixel centres)."""
    if u is None:
        u, v = cam.pixel_grid()
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t
    dw = rays @ R  # world directions with camera z = 1
    return (d_world - n_world @ C) / (dw @ n_world)


def test_normals_and_upsampling_of_a_plane():
    cam = Camera.from_fov(70, 160, 80)
    T = look_at([0, 0, 50.0], [0, 50.0, 0])
    n_w = np.array([0.0, 0.0, 1.0])
    depth = _plane_depth(cam, T, n_w, 0.0).astype(np.float32)
    nrm = normals_from_depth(depth, cam)
    ok = np.abs(nrm).sum(2) > 0
    assert ok.mean() > 0.85
    n_cam = T[:3, :3] @ n_w  # towards the camera: the camera is above the ground
    np.testing.assert_allclose(nrm[ok], np.broadcast_to(n_cam, nrm[ok].shape), atol=2e-3)
    # x2 upsampling samples our coordinate (c'/2 + .5, r'/2 + .5), as COLMAP's fusion reads it.
    up = upsample_depth(depth, 2)
    r, c = np.mgrid[0 : 2 * cam.height, 0 : 2 * cam.width]
    exact = _plane_depth(cam, T, n_w, 0.0, c / 2 + 0.5, r / 2 + 0.5)
    inner = (r < 2 * cam.height - 2) & (c < 2 * cam.width - 2)
    np.testing.assert_allclose(up[inner], exact[inner], rtol=2e-3)


def test_sweep_recovers_slanted_textured_plane():
    """Two-view geometry never rectified: a ground plane seen at 40 deg from a camera moving
    forward, rendered analytically with a noise texture; the sweep gets the plane."""
    rng = np.random.default_rng(1)
    tex = rng.random((512, 512))
    cam = Camera.from_fov(70, 256, 128)

    def render(T):
        u, v = cam.pixel_grid()
        rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)
        R, t = T[:3, :3], T[:3, 3]
        C = -R.T @ t
        dw = rays @ R
        lam = -C[2] / dw[..., 2]
        X = C + dw * lam[..., None]
        g = testing._value_noise(X[..., 0], X[..., 1], 1.5, tex) * 0.6
        g += 0.4 * testing._value_noise(X[..., 0], X[..., 1], 4.1, tex.T)
        return g.astype(np.float32), lam.astype(np.float32)

    poses = [look_at([0, y, 50.0], [0, y + 60.0, 0]) for y in (-4.0, 0.0, 4.0)]
    (g0, _), (g1, d1), (g2, _) = (render(T) for T in poses)
    views = [View(g, cam, T) for g, T in zip((g0, g1, g2), poses, strict=True)]
    depth, score = sweep_view(views[1], [views[0], views[2]], (40, 200),
                              SweepParams(best_k=2, min_zncc=0.5))  # fmt: skip
    ok = depth > 0
    # Near the top the rays of the three views are almost parallel (the focus of expansion is
    # on the horizon): those pixels are dropped, not guessed.
    assert ok.mean() > 0.6 and ok[-64:].mean() > 0.97
    rel = np.abs(depth[ok] - d1[ok]) / d1[ok]
    assert np.median(rel) < 0.005 and rel.mean() < 0.01 and (rel > 0.05).mean() < 0.02


# -- the MVS pixel convention through pycolmap's stereo_fusion --------------------------------
def _exact_fusion_workspace(toy, tmp_path):
    """The toy's exact depth maps and their normals in an MVS workspace, resampled for fusion
    (x2): (model, MVS workspace, fusion workspace)."""
    root, scene, names, gt = toy
    model = colmap_io.read_workspace(root / "workspace")
    mvs = tmp_path / "mvs"
    colmap_io.write_workspace(mvs, model.names, model.cameras, model.poses,
                              image_dir=root / "workspace" / "images", points=model.points,
                              shift_principal_point=True)  # fmt: skip
    for n in names:
        colmap_io.write_array(mvs / "stereo/depth_maps" / f"{n}.geometric.bin", gt[n])
        colmap_io.write_array(mvs / "stereo/normal_maps" / f"{n}.geometric.bin",
                              normals_from_depth(gt[n], model.cameras[n]))  # fmt: skip
    return model, mvs, prepare_fusion_maps(mvs, tmp_path / "fusion", names, 2)


def test_fusion_of_exact_depth_maps_lands_on_the_surface(toy, tmp_path):
    """Exact depth maps into the MVS workspace (principal point shifted by -0.5) and through
    pycolmap's real stereo_fusion: the fused points lie on the true surface, and projected back
    with the +0.5 projector they fill the frames."""
    root, scene, names, gt = toy
    model, mvs, fws = _exact_fusion_workspace(toy, tmp_path)
    pts, nrm = fuse(fws, tmp_path / "fused.ply", options=CONFS["cpu-planesweep"]["fusion"])
    assert len(pts) > 160 * 320
    assert clean_cloud(pts).mean() > 0.95
    covs = []
    for n in names:
        d = project_points(pts, model.cameras[n], model.poses[n])
        r = depth_vs_gt(d, gt[n], (30, 150))
        # Errors left are sub-pixel edge effects of the exact maps (~1.5 % of the pixels
        # at this size straddle a building edge).
        assert r["abs_rel"] < 0.006 and r["fine_delta1"] > 0.97, (n, r)
        covs.append(r["coverage"])
    assert np.mean(covs) > 0.75
    # Without the shift the same cloud would sit half a pixel off: check the shift is there.
    mv = colmap_io.read_workspace(mvs)
    np.testing.assert_allclose(mv.cameras[names[0]].cx, model.cameras[names[0]].cx - 0.5)


def test_fusion_through_the_bounded_cache_gives_the_same_cloud(toy, tmp_path):
    """Issue 17: fusion of many frames reads the maps through COLMAP's LRU cache, sized for a
    number of frames of the fusion grid, instead of loading every frame up front; the
    traversal is the same, so the cloud is too (compared bit for bit with the plain workspace).
    The cloud comes back with the values open3d's reader gives, and COLMAP's unused
    visibility file is not left behind."""
    import open3d as o3d

    root, scene, names, gt = toy
    _, _, fws = _exact_fusion_workspace(toy, tmp_path)
    opts = CONFS["cpu-planesweep"]["fusion"]
    H, W = (2 * s for s in gt[names[0]].shape)
    # Room for 6 of the 8 frames (COLMAP counts an RGB image, a depth and a 3-channel normal map).
    assert _fusion_cache(fws, opts, 1, 6) == pytest.approx(6 * W * H * 19 / 2**30)
    assert _fusion_cache(fws, opts, 1, 8) is None  # all fit: the faster plain workspace
    assert _fusion_cache(fws, opts, 1) is None  # the default: 8 frames are far below its bound
    assert _fusion_cache(fws, opts, 2, 6) is None  # the cache would force one thread
    assert _fusion_cache(fws, {**opts, "use_cache": False}, 1, 6) is None  # explicit wins
    plain = fuse(fws, tmp_path / "plain.ply", options=opts, num_threads=1)
    # Every toy frame sees every point, so the LRU must hold all 8 (6 thrash: see dense.py).
    cache = {**opts, "use_cache": True, "cache_size": 8 * W * H * 19 / 2**30}
    cached = fuse(fws, tmp_path / "cached.ply", options=cache, num_threads=1)
    assert len(plain[0]) > 160 * 320 and len(plain[1]) == len(plain[0])
    for a, b in zip(plain, cached, strict=True):
        np.testing.assert_array_equal(a, b)
    pc = o3d.io.read_point_cloud(str(tmp_path / "cached.ply"))
    np.testing.assert_array_equal(np.asarray(pc.points), cached[0])
    np.testing.assert_array_equal(np.asarray(pc.normals), cached[1])
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".vis")]


# -- view selection ----------------------------------------------------------------------------
def test_sources_spread_behind_and_ahead(toy):
    root, scene, names, gt = toy
    model = colmap_io.read_workspace(root / "workspace")
    src = select_sources(model, names[4], names, 4)
    idx = sorted(names.index(s) for s in src)
    assert len(idx) == 4 and 4 not in idx
    assert min(idx) < 4 < max(idx)  # both sides of the reference in forward flight


# -- the stage ---------------------------------------------------------------------------------
def test_backend_choice_follows_pycolmap_cuda():
    conf = resolve_conf(CONFS["auto"])
    assert conf["backend"] == ("cuda-patchmatch" if pycolmap.has_cuda else "cpu-planesweep")
    assert resolve_conf("cpu-planesweep")["backend"] == "cpu-planesweep"
    fast = resolve_conf("cpu-planesweep-fast")
    assert fast["backend"] == "cpu-planesweep" and fast["fusion_upsample"] == 1
    if not pycolmap.has_cuda:
        with pytest.raises(InputError, match="pycolmap-cuda12"):
            resolve_conf("cuda-patchmatch")
    with pytest.raises(InputError, match="backend"):
        resolve_conf({"backend": "opencl"})
    # Overrides merge deeply into the preset.
    c = resolve_conf({"backend": "cpu-planesweep", "sweep": {"min_zncc": 0.4}})
    assert c["sweep"]["min_zncc"] == 0.4 and c["sweep"]["window_fine"] == 7


def test_cpu_stage_end_to_end(toy, tmp_path):
    """The CPU back-end on the toy city: COLMAP-format maps written, fused by pycolmap, dense
    labels against GT, roof check against the LiDAR, record written last, resume."""
    root, scene, names, gt = toy
    out = tmp_path / "dense"
    # A horizon mask on one frame: its top 40 % gets no label.
    masks = tmp_path / "masks"
    masks.mkdir()
    m = np.full(gt[names[3]].shape, 255, np.uint8)
    m[: int(0.4 * m.shape[0])] = 0
    cv2.imwrite(str(masks / f"{names[3]}.png"), m)
    rec_path = main(CONFS["auto"], root / "workspace", out, lidar=[root / "lidar.las"],
                    masks=masks)  # fmt: skip
    rec = json.loads(rec_path.read_text())
    qa = json.loads((out / "qa.json").read_text())
    assert rec["backend"] == qa["backend"] == resolve_conf(CONFS["auto"])["backend"]
    for n in names:
        d = colmap_io.read_array(out / "mvs/stereo/depth_maps" / f"{n}.geometric.bin")
        nm = colmap_io.read_array(out / "mvs/stereo/normal_maps" / f"{n}.geometric.bin")
        assert d.shape == gt[n].shape and nm.shape == (*gt[n].shape, 3)
    rows = [depth_vs_gt(np.load(out / depth_relpath(n)), gt[n], (30, 150)) for n in names]
    absrel = np.mean([r["abs_rel"] for r in rows])
    cov = np.mean([r["coverage"] for r in rows])
    # Measured 0.0043 and 81 % at this size (the 512x1024 figures are in the report).
    assert absrel < 0.01, absrel
    assert cov > 0.7, cov
    lab3 = np.load(out / depth_relpath(names[3]))
    assert not lab3[m == 0].any() and (lab3[m > 0] > 0).mean() > 0.4
    roof = qa["lidar_roof_check"]
    assert roof["n_used"] > 1000
    assert roof["point_to_surface"]["median"] < 0.3
    assert set(rec["outputs"]) >= {"qa.json", "dense_cloud.ply",
                                   *(depth_relpath(n) for n in names)}  # fmt: skip
    # Up to date: a second call returns the record untouched; a corrupt output reruns.
    mtime = rec_path.stat().st_mtime_ns
    kw = dict(lidar=[root / "lidar.las"], masks=masks)
    assert main(CONFS["auto"], root / "workspace", out, **kw) == rec_path
    assert rec_path.stat().st_mtime_ns == mtime
    (out / depth_relpath(names[0])).write_bytes(b"junk")
    first = {n: np.load(out / depth_relpath(n)) for n in names[1:]}
    main(CONFS["auto"], root / "workspace", out, **kw)
    np.testing.assert_array_equal(np.load(out / depth_relpath(names[0])).shape, gt[names[0]].shape)
    # That rerun resumed from the raw sweeps already there (same inputs): same labels.
    qa2 = json.loads((out / "qa.json").read_text())
    if qa2["backend"] == "cpu-planesweep":
        assert all(qa2["frames"][n].get("resumed") for n in names)
    for n in names[1:]:
        np.testing.assert_array_equal(np.load(out / depth_relpath(n)), first[n])
    # Other inputs (a changed conf) never reuse those maps.
    main({"backend": "auto", "sweep": {"min_zncc": 0.55}}, root / "workspace", out, **kw)
    qa3 = json.loads((out / "qa.json").read_text())
    assert not any(qa3["frames"][n].get("resumed") for n in names)


def test_stage_input_errors(toy, tmp_path):
    root, scene, names, gt = toy
    with pytest.raises(InputError, match="sparse"):
        main(CONFS["auto"], tmp_path / "nowhere", tmp_path / "o")
    with pytest.raises(InputError, match="not posed"):
        main(CONFS["auto"], root / "workspace", tmp_path / "o", frames=["nope.png"])
    with pytest.raises(InputError, match="unknown dense conf"):
        main("gpu-magic", root / "workspace", tmp_path / "o")


# -- LiDAR check -------------------------------------------------------------------------------
def test_lidar_check_distances(tmp_path):
    rng = np.random.default_rng(2)
    # Reconstructed roof: a 20x20 m plane at z=10 sampled every 0.15 m, 2 cm noise.
    g = np.arange(0, 20, 0.15)
    gx, gy = np.meshgrid(g, g)
    cloud = np.c_[gx.ravel(), gy.ravel(), 10 + rng.normal(0, 0.02, gx.size)]
    # LiDAR roof 0.1 m above it, plus roof points of a building outside the reconstruction,
    # plus ground (class 2) that must be ignored; coordinates in a CRS with a global shift.
    shift = np.array([500000.0, 5780000.0, 40.0])
    roof = np.c_[rng.uniform(1, 19, (3000, 2)), np.full(3000, 10.1)]
    far = np.c_[rng.uniform(50, 60, (500, 2)), np.full(500, 12.0)]
    ground = np.c_[rng.uniform(0, 20, (800, 2)), np.zeros(800)]
    pts = np.r_[roof, far, ground] + shift
    cls = np.r_[np.full(3500, 6), np.full(800, 2)]
    las = testing.write_las(tmp_path / "tile.las", pts, cls)
    L = read_lidar_points([las], classes=(6,), shift=shift)
    assert len(L) == 3500
    np.testing.assert_allclose(L[:3000].mean(axis=0), roof.mean(axis=0), atol=2e-3)
    res = lidar_check(cloud, L)
    assert res["n_used"] == 3000  # the building outside the reconstruction does not count
    s = res["point_to_surface"]
    assert abs(s["median"] - 0.1) < 0.01 and abs(s["mean"] - 0.1) < 0.01
    assert s["p80"] < 0.12 and s["frac_below_0.35"] == 1.0
    assert res["point_to_cloud"]["median"] >= s["median"]  # nearest point: biased upwards
    bad = tmp_path / "bad.las"
    bad.write_bytes(b"not a las file")
    with pytest.raises(InputError, match="bad.las"):
        read_lidar_points([bad])
