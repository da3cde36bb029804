"""Tests of the synthetic world (uavid3d.synth) against independent geometry: the GT of one
frame re-projected into another, LiDAR points on the rendered surfaces, the GDEM against the
terrain after the datum offset, GCPs and flight logs against the GT poses, file formats opened
with laspy / rasterio, determinism. The world is the ``tiny`` preset (seconds)."""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uavid3d import PROTOCOL_VERSION
from uavid3d.camera import Camera, pose_angles, transform_points
from uavid3d.errors import InputError
from uavid3d.project import project_points
from uavid3d.store import read_dataset, read_scene, verify

# another seed re-checks everything: UAVID3D_SYNTH_SEED=11 pytest tests/test_synth.py
SEED = int(os.environ.get("UAVID3D_SYNTH_SEED", "3"))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from uavid3d.synth import generate

    out = tmp_path_factory.mktemp("synth") / "tiny"
    generate("tiny", out, seed=SEED, progress=False)
    return out


@pytest.fixture(scope="module")
def world():
    from uavid3d.synth import PRESETS, build_world

    return build_world(PRESETS["tiny"], SEED)


@pytest.fixture(scope="module")
def info(tiny):
    return json.loads((tiny / "world.json").read_text())


def _scenes(tiny):
    index, scenes = read_dataset(tiny / "gt")
    return index, {s.scene_id: s for s in scenes}


# -- layout and store --------------------------------------------------------------------------
def test_layout_and_store(tiny, info):
    index, scenes = _scenes(tiny)
    assert index["protocol_version"] == PROTOCOL_VERSION
    assert sorted(scenes) == ["tiny-a", "tiny-b"]
    assert verify(tiny / "gt") == []
    a = scenes["tiny-a"]
    assert {f.sequence for f in a.frames} == {"seq1", "seq2"}
    assert a.meta.depth_range == (30.0, 150.0)
    assert a.meta.crs == "EPSG:25832" and a.meta.vertical_datum == "DHHN2016"
    for f in a.frames:
        assert f.frame_id == f"{f.sequence}_{f.index:06d}"
        assert (tiny / "sequences" / f.sequence / "Images" / f"{f.index:06d}.png").is_file()
        assert (tiny / "sequences" / f.sequence / "Labels" / f"{f.index:06d}.png").is_file()
        for m in ("da-like", "ssl-like"):
            assert (tiny / "predictions" / m / f"{f.frame_id}.npy").is_file()
    # every path in scene.json sources resolves from the scene folder
    src = a.meta.sources
    for rel in [*src["lidar"]["files"], *src["gdem"]["files"], src["gcp"]["file"],
                *src["flightlog"]["files"].values(), *src["sequences"].values()]:  # fmt: skip
        assert (a.dir / rel).exists(), rel
    assert src["geoid"]["offset_m"] == info["geoid_offset_m"]
    assert info["seed"] == SEED and info["global_shift"] == list(a.meta.global_shift)
    # GT rgb of the store is the same image as the raw frame (no lens distortion in tiny)
    f = a.frames[0]
    raw = (tiny / "sequences" / f.sequence / "Images" / f"{f.index:06d}.png").read_bytes()
    assert a.rgb_path(f.frame_id).read_bytes() == raw


def test_gt_depth_and_poses(tiny, world):
    _, scenes = _scenes(tiny)
    for s in scenes.values():
        for f in s.frames:
            d = s.load_depth(f.frame_id)
            assert d.dtype == np.float32 and d.shape == (96, 192)
            ok = d > 0
            assert ok.mean() > 0.99  # 45 deg pitch over a large world: no sky
            assert 20 < np.median(d[ok]) < 120
            C = -f.cam_from_world[:3, :3].T @ f.cam_from_world[:3, 3]
            ground = world.surface_height(C[:1], C[1:2])[0]
            assert abs((C[2] - ground) - f.agl_m) < 1e-6
            assert 25 < f.agl_m < 70
            ang = pose_angles(f.cam_from_world)
            assert 40 < ang["pitch"] < 50 and abs(ang["roll"]) < 2


# -- ground truth against independent geometry -------------------------------------------------
def _sample_disparity(D, uv):
    """Bilinear sample of 1/D at continuous pixel coordinates (pixel centres at +0.5): exact on
    planes, since disparity is affine in the image for a plane. NaN near depth edges or
    holes."""
    import cv2

    disp = np.where(D > 0, 1.0 / np.maximum(D, 1e-6), 0).astype(np.float32)
    m = (uv - 0.5).astype(np.float32)
    val = cv2.remap(disp, m[:, :1], m[:, 1:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)[
        :, 0
    ]
    lo = cv2.erode(disp, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    hi = cv2.dilate(disp, np.ones((3, 3), np.uint8))
    smooth = (lo > 0) & (hi < 1.03 * lo)
    ok = cv2.remap(smooth.astype(np.uint8), m[:, :1], m[:, 1:], cv2.INTER_NEAREST)[:, 0] > 0
    return np.where(ok & (val > 0), val, np.nan)


def _reproject(scene, fi, fj):
    """GT depth of frame i, back-projected and projected into frame j with the shared
    projector (which decides visibility); the z-depth of each visible point in j against j's
    GT at the point's exact sub-pixel position."""
    Di = scene.load_depth(fi.frame_id)
    Dj = scene.load_depth(fj.frame_id)
    P = fi.camera.backproject_world(Di, fi.cam_from_world)
    res = project_points(P.astype(np.float32), fj.camera, fj.cam_from_world, return_index=True)
    idx = res.index[res.index >= 0]
    pc = transform_points(fj.cam_from_world, P[idx])
    g = 1.0 / _sample_disparity(Dj, fj.camera.project(pc))
    ok = np.isfinite(g)
    return pc[ok, 2], g[ok]


def test_multiview_consistency(tiny):
    _, scenes = _scenes(tiny)
    a = scenes["tiny-a"]
    fr = {f.frame_id: f for f in a.frames}
    pairs = [("seq1_000000", "seq1_000001"), ("seq1_000000", "seq1_000003"),
             ("seq2_000000", "seq2_000002"), ("seq1_000001", "seq2_000001")]  # fmt: skip
    checked = 0
    for i, j in pairs:
        p, g = _reproject(a, fr[i], fr[j])
        if len(p) < 500:  # seq1 and seq2 may look at different parts of the area
            continue
        rel = np.abs(p - g) / g
        # uint16 depth PNGs quantise to 1/64 m: ~2e-4 relative at 50 m
        assert np.median(rel) < 1e-3, (i, j, np.median(rel))
        assert np.mean(rel < 0.01) > 0.95, (i, j, np.mean(rel < 0.01))
        checked += 1
    assert checked >= 3


def _read_lidar(tiny, scene):
    import laspy

    pts, cls = [], []
    for rel in scene.meta.sources["lidar"]["files"]:
        las = laspy.read(scene.dir / rel)
        pts.append(np.c_[las.x, las.y, las.z])
        cls.append(np.asarray(las.classification))
    return np.concatenate(pts), np.concatenate(cls)


def test_lidar_format_and_crs(tiny):
    import laspy

    _, scenes = _scenes(tiny)
    files = sorted((tiny / "lidar").iterdir())
    assert {p.suffix for p in files} == {".las", ".laz"}  # tiny alternates the formats
    for p in files:
        las = laspy.read(p)
        assert str(las.header.version) == "1.4" and las.header.point_format.id == 6
        crs = las.header.parse_crs()
        assert crs.is_compound
        assert crs.sub_crs_list[0].to_epsg() == 25832 and crs.sub_crs_list[1].to_epsg() == 7837
        assert set(np.unique(las.classification)) <= {1, 2, 5, 6, 9}
        assert 2 in set(np.unique(las.classification))
        rn, nr = np.asarray(las.return_number), np.asarray(las.number_of_returns)
        assert np.all(rn <= nr) and np.all(nr >= 1)
        # coordinates are unshifted UTM: eastings in the zone, the tile from its name
        _, e0, n0 = p.stem.split("_")
        assert np.all((las.x >= int(e0)) & (las.x < int(e0) + 200))
        assert np.all((las.y >= int(n0)) & (las.y < int(n0) + 200))
    pts, cls = _read_lidar(tiny, scenes["tiny-a"])
    area = 2 * 2 * 150.0**2  # tiny: area a is at least 300 m square
    assert len(pts) / area > 0.5


def test_lidar_points_lie_on_rendered_surfaces(tiny, info):
    """Ground and building points of objects unchanged between the epochs, projected into the
    GT frames, agree with the rendered depth."""
    _, scenes = _scenes(tiny)
    a = scenes["tiny-a"]
    pts, cls = _read_lidar(tiny, a)
    P = (pts - np.asarray(a.meta.global_shift)).astype(np.float32)
    # compare ground and building points outside the changed objects; all points take part
    # in the occlusion test (a bush's canopy hides the last returns below it)
    use = np.isin(cls, (2, 6))
    # changed objects (bbox + 1.5 m) painted on a 0.5 m grid, then looked up per point
    x0, y0 = P[:, 0].min() - 5, P[:, 1].min() - 5
    nx, ny = int((P[:, 0].max() - x0) / 0.5) + 10, int((P[:, 1].max() - y0) / 0.5) + 10
    changed = np.zeros((ny, nx), bool)
    for ch in info["epoch_changes"]:
        b = np.asarray(ch["bbox"])
        i0, j0 = np.floor((b[:2] - 1.5 - [x0, y0]) / 0.5).astype(int)
        i1, j1 = np.ceil((b[3:5] + 1.5 - [x0, y0]) / 0.5).astype(int)
        changed[max(j0, 0) : max(j1, 0), max(i0, 0) : max(i1, 0)] = True
    gi = ((P[:, 0] - x0) / 0.5).astype(int)
    gj = ((P[:, 1] - y0) / 0.5).astype(int)
    use &= ~changed[gj, gi]
    diffs = []
    for f in a.frames:
        res = project_points(P, f.camera, f.cam_from_world, return_index=True)
        D = a.load_depth(f.frame_id)
        ok = (res.index >= 0) & (D > 0)
        ok[ok] = use[res.index[ok]]
        diffs.append((res.depth[ok] - D[ok]) / D[ok])
    d = np.concatenate(diffs)
    assert len(d) > 2000
    assert np.median(np.abs(d)) < 3e-3
    assert np.mean(np.abs(d) < 0.02) > 0.9


def test_gdem_format_and_datum(tiny, world, info):
    import rasterio

    p = next((tiny / "gdem").glob("*.tif"))
    with rasterio.open(p) as ds:
        assert ds.crs.to_epsg() == 4326
        assert ds.dtypes[0] == "float32" and ds.nodata == -32767
        assert ds.tags()["AREA_OR_POINT"] == "Point"
        dlon, dlat = ds.res
        assert dlat == pytest.approx(1 / 3600, rel=1e-9)
        assert dlon == pytest.approx(1.5 / 3600, rel=1e-9)  # 52 deg N: 1.5" band
        Z = ds.read(1).astype(np.float64)
        H, W = Z.shape
        # pixel-is-point: post centres at multiples of the spacing
        lon = ds.transform.c + dlon * (np.arange(W) + 0.5)
        lat = ds.transform.f - dlat * (np.arange(H) + 0.5)
    assert np.allclose(np.round(lon / dlon), lon / dlon, atol=1e-6)
    LON, LAT = np.meshgrid(lon, lat)
    x, y = world.from_lonlat(LON.ravel(), LAT.ravel())
    ortho = Z.ravel() - info["geoid_offset_m"]
    terrain = world.surface_height(x, y)
    sigma = info["gdem"]["noise_m"]
    # posts over open ground (nothing above the terrain in the footprint)
    s = 5
    off = (np.arange(s) + 0.5) / s - 0.5
    open_ = np.ones(len(x), bool)
    for dx in off * dlon:
        for dy in off * dlat:
            xs, ys = world.from_lonlat(LON.ravel() + dx, LAT.ravel() + dy)
            top, _ = world.dsm_height(xs, ys, "lidar")
            open_ &= np.abs(top - world.surface_height(xs, ys)) < 0.05
    assert open_.sum() > 50
    r = ortho[open_] - terrain[open_]
    assert abs(r.mean()) < 0.35 * sigma + 0.2
    assert 0.7 * sigma < r.std() < 1.3 * sigma
    assert np.all(np.abs(r) < 5 * sigma)
    # everywhere: within the noise of the terrain plus the partially seen objects
    assert np.all(ortho - terrain > -5 * sigma)
    assert np.all(ortho - terrain < 5 * sigma + 0.6 * 25)
    # without the datum offset the GDEM is tens of metres off
    assert np.median(Z.ravel() - terrain) > 40


def test_gcp_list(tiny, info):
    _, scenes = _scenes(tiny)
    lines = (tiny / "gcp_list.txt").read_text().splitlines()
    assert lines[0] == "EPSG:25832"
    frames = {}
    for s in scenes.values():
        for f in s.frames:
            frames[f"{f.sequence}/Images/{f.index:06d}.png"] = (s, f)
    per = {}
    for ln in lines[1:]:
        gx, gy, gz, u, v, img, name = ln.split()
        s, f = frames[img]
        assert (tiny / "sequences" / img).is_file()
        P = np.array([[float(gx), float(gy), float(gz)]]) - np.asarray(s.meta.global_shift)
        uv = f.camera.project(transform_points(f.cam_from_world, P))[0]
        assert np.hypot(uv[0] - float(u), uv[1] - float(v)) < 4 * 0.7 * 1.5
        per.setdefault(name, set()).add(img)
    assert len(per) >= 4
    assert all(len(v) >= 2 for v in per.values())
    assert set(per) <= {g["name"] for g in info["gcps"]}


def test_flight_log(tiny, info):
    _, scenes = _scenes(tiny)
    from uavid3d.synth import PRESETS, build_world

    w = build_world(PRESETS["tiny"], SEED)
    geoid = info["geoid_offset_m"]
    for s in scenes.values():
        for seq in {f.sequence for f in s.frames}:
            rows = list(csv.DictReader((tiny / "flightlog" / f"{seq}.csv").open()))
            assert list(rows[0]) == ["time_s", "image", "lat", "lon", "abs_alt_m", "rel_alt_m"]
            assert rows[0]["image"] == "" and float(rows[0]["rel_alt_m"]) == 0.0
            frames = sorted((f for f in s.frames if f.sequence == seq), key=lambda f: f.index)
            assert [r["image"] for r in rows[1:]] == [f"{f.index:06d}.png" for f in frames]
            lon = np.array([float(r["lon"]) for r in rows])
            lat = np.array([float(r["lat"]) for r in rows])
            x, y = w.from_lonlat(lon, lat)
            C = np.array([-f.cam_from_world[:3, :3].T @ f.cam_from_world[:3, 3] for f in frames])
            assert np.max(np.hypot(x[1:] - C[:, 0], y[1:] - C[:, 1])) < 8.0
            # take-off point: on the ground below frame 0 (the altitude sync reference)
            assert np.hypot(x[0] - C[0, 0], y[0] - C[0, 1]) < 8.0
            rel = np.array([float(r["rel_alt_m"]) for r in rows[1:]])
            home_z = w.surface_height(C[:1, 0], C[:1, 1])[0]
            assert np.max(np.abs(rel - (C[:, 2] - home_z))) < 0.6
            ab = np.array([float(r["abs_alt_m"]) for r in rows[1:]])
            assert np.max(np.abs(ab - (C[:, 2] + geoid))) < 15.0  # GPS bias + noise


# -- predictions -------------------------------------------------------------------------------
def test_predictions(tiny):
    from uavid3d.synth.predictions import reference_lsq_metrics

    _, scenes = _scenes(tiny)
    a = scenes["tiny-a"]
    lo, hi = a.meta.depth_range
    card = json.loads((tiny / "predictions" / "da-like" / "model.json").read_text())
    assert card["kind"] == "relative-disparity"
    res = {"da-like": [], "ssl-like": []}
    scales = []
    for f in a.frames:
        gt = a.load_depth(f.frame_id)
        for m in res:
            pred = np.load(tiny / "predictions" / m / f"{f.frame_id}.npy")
            assert pred.dtype == np.float32 and np.all(np.isfinite(pred))
            if m == "da-like":
                assert pred.shape == gt.shape
                med = np.median(pred)
                assert abs(med) < 1e-5 and np.mean(np.abs(pred - med)) == pytest.approx(
                    1.0, rel=1e-4
                )
            else:
                assert pred.shape == (48, 96) and np.all(pred > 0)
                if f.sequence == "seq1":
                    import cv2

                    up = cv2.resize(
                        pred, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_LINEAR
                    )
                    ok = gt > 0
                    scales.append(np.median(up[ok] * gt[ok]))
            res[m].append(reference_lsq_metrics(pred, gt, (lo, hi))["abs_rel"])
    da, ssl = np.mean(res["da-like"]), np.mean(res["ssl-like"])
    assert 0.008 < da < 0.06, da
    assert da < ssl < 0.2, (da, ssl)
    # the self-supervised-like model's scale drifts between frames
    assert np.ptp(np.log(scales)) > 0.02


# -- determinism -------------------------------------------------------------------------------
def _digest(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}  # fmt: skip


def test_same_seed_same_bytes(tmp_path):
    from uavid3d.synth import generate

    a = generate("tiny", tmp_path / "a", seed=7, frames=2, size=(48, 96), progress=False)
    b = generate("tiny", tmp_path / "b", seed=7, frames=2, size=(48, 96), progress=False)
    da, db = _digest(a), _digest(b)
    assert da == db
    c = generate("tiny", tmp_path / "c", seed=8, frames=2, size=(48, 96), progress=False)
    dc = _digest(c)
    # the same layout; only the LiDAR tile names may differ, and each world lists its own tiles
    assert {k for k in dc if not k.startswith("lidar/")} == {k for k in da if not k.startswith("lidar/")}
    for root, d in ((a, da), (c, dc)):
        tiles = json.loads((root / "world.json").read_text())["lidar"]["files"]
        assert sorted(f for fs in tiles.values() for f in fs) == sorted(k for k in d if k.startswith("lidar/"))
    assert dc.get("sequences/seq1/Images/000000.png") != da["sequences/seq1/Images/000000.png"]



def test_a_subset_of_sequences_is_the_full_worlds_sequences(tmp_path, tiny):
    """Rendering only area b's sequence gives its files byte for byte as in the full world
    (same LiDAR, GDEM, GCP targets and pixel noise), and nothing of the other sequences."""
    from uavid3d.synth import generate

    sub = generate("tiny", tmp_path / "b", seed=SEED, progress=False, sequences=["seq3"])
    full, part = _digest(tiny), _digest(sub)
    gt_b = "gt/tiny-b/"
    for k, v in part.items():
        if k in ("world.json", "gcp_list.txt", "gt/dataset.json"):
            continue
        assert full.get(k) == v, k
    assert not any("seq1" in k or "seq2" in k or k.startswith("gt/tiny-a/") for k in part)
    assert any(k.startswith(gt_b) for k in part) and any(k.startswith("lidar/") for k in part)
    # the GCP list: exactly the full list's lines of seq3's images
    lines = (tiny / "gcp_list.txt").read_text().splitlines()
    assert (sub / "gcp_list.txt").read_text().splitlines() == [lines[0]] + [ln for ln in lines[1:] if " seq3/" in ln]
    assert json.loads((sub / "world.json").read_text())["rendered_sequences"] == ["seq3"]
    with pytest.raises(InputError, match="seq9"):
        generate("tiny", tmp_path / "x", seed=SEED, progress=False, sequences=["seq9"])
    assert not (tmp_path / "x").exists()  # refused before anything is written

# -- units ---------------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(st.floats(0, 359.9), st.floats(5, 85), st.floats(-10, 10))
def test_rotation_from_angles_matches_pose_angles(heading, pitch, roll):
    from uavid3d.synth.flight import rotation_from_angles

    T = rotation_from_angles(np.array([1.0, 2.0, 50.0]), heading, pitch, roll)
    ang = pose_angles(T)
    assert ang["pitch"] == pytest.approx(pitch, abs=1e-6)
    assert ang["roll"] == pytest.approx(roll, abs=1e-6)
    assert (ang["heading"] - heading + 180) % 360 - 180 == pytest.approx(0, abs=1e-6)
    assert np.allclose(-T[:3, :3].T @ T[:3, 3], [1, 2, 50])


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.integers(0, 30), st.integers(0, 30))
def test_terrain_height_is_the_mesh(world, fx, fy, i, j):
    """surface_height equals the ray-cast hit on the terrain triangles (vertical ray, terrain
    only: at a cell far from any object)."""
    t = world.terrain
    x = t.x0 + (i + fx) * t.step
    y = t.y0 + (j + fy) * t.step
    h = world.surface_height(np.array([x]), np.array([y]))[0]
    # the plane of the cell's triangle through its three vertices
    a, b, c, d = t.H[j, i], t.H[j, i + 1], t.H[j + 1, i], t.H[j + 1, i + 1]
    expect = a + fx * (b - a) + fy * (d - b) if fy <= fx else a + fy * (c - a) + fx * (d - c)
    assert h == pytest.approx(expect, abs=1e-9)
    top, _ = world.dsm_height(np.array([x]), np.array([y]))
    assert top[0] == pytest.approx(h, abs=2e-3)  # the grid's corner is far from the areas


@settings(max_examples=60, deadline=None)
@given(st.floats(-50, 50), st.floats(0.2, 5.0), st.floats(0.01, 0.9), st.floats(1e-3, 3.0))
def test_pulse_aa_is_a_box_filter(x, period, duty, fp):
    from uavid3d.synth.textures import pulse_aa

    width = duty * period
    v = float(pulse_aa(np.array([x]), period, width, np.array([fp]))[0])
    # numeric box filter of the pulse train over the footprint
    s = np.linspace(x - fp / 2, x + fp / 2, 4001)
    ref = np.mean(np.mod(s, period) < width)
    assert v == pytest.approx(ref, abs=2e-3 + 1.0 / 4000 * period / fp)


def test_presets_and_overrides():
    from uavid3d.synth import PRESETS

    assert {"flat-urban", "hilly-mixed", "flat-shallow", "hilly-lake", "tiny"} <= set(PRESETS)
    assert PRESETS["flat-shallow"].depth_range == (50.0, 250.0)
    for p in PRESETS.values():
        areas = {a.name for a in p.areas}
        assert {s.area for s in p.sequences} <= areas and len(areas) >= 2
        assert sum(1 for s in p.sequences if s.area == "a") >= 2
    q = PRESETS["flat-urban"].with_overrides(frames=5, size=(64, 128))
    assert all(s.frames == 5 for s in q.sequences) and q.camera.size == (64, 128)
    with pytest.raises(ValueError):
        PRESETS["tiny"].with_overrides(frames=1)


def test_cli(tmp_path):
    from uavid3d.cli.synth import register

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    register(sub)
    args = parser.parse_args(["synth", "tiny", "--out", str(tmp_path / "o"), "--seed", "1",
                              "--frames", "2", "--size", "48x96", "--no-progress"])  # fmt: skip
    assert args.size == (48, 96)
    assert args.func(args) == 0
    s = read_scene(tmp_path / "o" / "gt" / "tiny-a", check=True)
    assert s.meta.image_size == (48, 96) and len(s.frames) == 4
    with pytest.raises(SystemExit):
        parser.parse_args(["synth", "tiny", "--out", "x", "--size", "big"])


def test_lens_distortion_frames_are_distorted(world):
    """With lens distortion the raw frame is rendered through the distortion, the GT stays
    pinhole: a world point lands where OpenCV's model says, in each image."""
    import cv2

    from uavid3d.synth.flight import camera_poses
    from uavid3d.synth.generate import DEFAULT_LENS_DISTORTION
    from uavid3d.synth.render import Renderer, pixel_rays

    cam = Camera.from_fov(72.0, 192, 96)
    dist = np.array(DEFAULT_LENS_DISTORTION)
    rays = pixel_rays(cam, dist)
    # re-distort the rays: they must land on the pixel centres they came from
    K = cam.K.copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    uv, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    u, v = cam.pixel_grid()
    assert np.allclose(uv.reshape(-1, 2) + 0.5, np.c_[u.ravel(), v.ravel()], atol=1e-3)
    T = camera_poses(world, world.preset.sequences[0])["poses"][0]
    r = Renderer(world)
    a = r.render(cam, T)
    b = r.render(cam, T, distortion=dist)
    assert a.depth[48, 96] == pytest.approx(b.depth[48, 96], rel=0.02)  # centre: tiny distortion
    assert not np.array_equal(a.rgb, b.rgb)


def test_generate_with_lens_distortion_and_video(tmp_path):
    import cv2

    from uavid3d.synth import generate

    out = generate("tiny", tmp_path / "d", seed=2, frames=3, size=(72, 144), distortion=True,
                   video=True, progress=False)  # fmt: skip
    info = json.loads((out / "world.json").read_text())
    assert info["camera"]["model"] == "OPENCV"
    s = read_scene(out / "gt" / "tiny-a", check=True)
    f = s.frames[0]
    raw = cv2.imread(str(out / "sequences" / f.sequence / "Images" / f"{f.index:06d}.png"))
    gt = cv2.imread(str(s.rgb_path(f.frame_id)))
    assert raw.shape == gt.shape and not np.array_equal(raw, gt)  # raw distorted, GT pinhole
    cap = cv2.VideoCapture(str(out / "sequences" / "seq1" / "seq1.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 3
    # GCP observations are in the distorted (raw) images
    k1, k2, p1, p2 = info["camera"]["distortion_k1_k2_p1_p2"]
    frames = {f"{f.sequence}/Images/{f.index:06d}.png": f for f in s.frames}
    for ln in (out / "gcp_list.txt").read_text().splitlines()[1:]:
        gx, gy, gz, u, v, img, _name = ln.split()
        if img not in frames:
            continue
        fr = frames[img]
        P = np.array([[float(gx), float(gy), float(gz)]]) - np.asarray(s.meta.global_shift)
        pc = transform_points(fr.cam_from_world, P)[0]
        x, y = pc[0] / pc[2], pc[1] / pc[2]
        r2 = x * x + y * y
        rad = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        uu = fr.camera.fx * xd + fr.camera.cx
        vv = fr.camera.fy * yd + fr.camera.cy
        assert np.hypot(uu - float(u), vv - float(v)) < 3.0
