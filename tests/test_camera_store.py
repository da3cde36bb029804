"""Camera/pose conventions and the canonical store."""

import json

import numpy as np
import pycolmap
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uavid3d.camera import (
    Camera,
    camera_center,
    from_pycolmap,
    invert_pose,
    look_at,
    pose_angles,
    pose_from_pycolmap,
    pose_from_qt,
    pose_to_pycolmap,
    qt_from_pose,
    to_pycolmap,
    transform_points,
)
from uavid3d.store import (
    FrameRecord,
    SceneMeta,
    SceneWriter,
    StoreError,
    read_dataset,
    read_scene,
    verify,
    write_dataset_index,
)

CAM = Camera.from_params(800.0, 810.0, 512.3, 255.7, 1024, 512)


@settings(max_examples=50, deadline=None)
@given(q=st.lists(st.floats(-1, 1), min_size=4, max_size=4), t=st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3))
def test_quaternion_round_trip(q, t):
    q = np.array(q)
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0, 0, 0])
    T = pose_from_qt(q, t)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    q2, t2 = qt_from_pose(T)
    np.testing.assert_allclose(pose_from_qt(q2, t2), T, atol=1e-12)
    assert q2[0] >= 0


def test_quaternion_order_is_wxyz_like_colmap():
    T = look_at([3.0, -2.0, 50.0], [10.0, 40.0, 0.0])
    rig = pose_to_pycolmap(T)
    x, y, z, w = np.asarray(rig.rotation.quat)  # Eigen stores x, y, z, w
    q, _ = qt_from_pose(T)
    np.testing.assert_allclose(q, np.sign(w) * np.array([w, x, y, z]), atol=1e-12)
    np.testing.assert_allclose(pose_from_pycolmap(rig), T, atol=1e-12)


def test_camera_center_and_inverse():
    C = np.array([12.0, -4.0, 45.0])
    T = look_at(C, [0, 50, 0])
    np.testing.assert_allclose(camera_center(T), C, atol=1e-12)
    np.testing.assert_allclose(invert_pose(T) @ T, np.eye(4), atol=1e-12)
    # the target lies on the optical axis in front of the camera
    p = transform_points(T, np.array([[0, 50.0, 0]]))[0]
    assert p[2] > 0 and abs(p[0]) < 1e-9 and abs(p[1]) < 1e-9


def test_pose_angles():
    T = look_at([0, 0, 45.0], [0, 45.0, 0])  # heading north, 45 deg down
    a = pose_angles(T)
    assert a["pitch"] == pytest.approx(45.0)
    assert a["roll"] == pytest.approx(0.0, abs=1e-9)
    assert a["heading"] == pytest.approx(0.0, abs=1e-9) or a["heading"] == pytest.approx(360.0)
    east = pose_angles(look_at([0, 0, 10.0], [10.0, 0, 10.0]))
    assert east["pitch"] == pytest.approx(0.0, abs=1e-9) and east["heading"] == pytest.approx(90.0)
    # roll the camera by 10 deg about its optical axis: right side goes down
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    Rz = np.eye(4)
    Rz[:2, :2] = [[c, s], [-s, c]]
    rolled = pose_angles(Rz @ T)
    assert rolled["pitch"] == pytest.approx(45.0)
    assert abs(rolled["roll"]) == pytest.approx(10.0)


def test_backprojection_round_trip():
    rng = np.random.default_rng(0)
    depth = rng.uniform(30, 150, CAM.shape)
    depth[:10] = 0
    T = look_at([0, 0, 45.0], [0, 45.0, 0])
    world = CAM.backproject_world(depth, T)
    pc = transform_points(T, world)
    uv = CAM.project(pc)
    u, v = CAM.pixel_grid()
    valid = depth > 0
    np.testing.assert_allclose(uv[:, 0], u[valid], atol=1e-8)
    np.testing.assert_allclose(uv[:, 1], v[valid], atol=1e-8)
    np.testing.assert_allclose(pc[:, 2], depth[valid], rtol=1e-12)


def test_resize_and_crop_keep_projection():
    p = np.array([[3.0, -2.0, 40.0], [-10.0, 5.0, 90.0]])
    uv = CAM.project(p)
    small = CAM.resize(512, 256)
    np.testing.assert_allclose(small.project(p), uv * [512 / 1024, 256 / 512])
    crop = CAM.crop(100, 50, 600, 400)
    np.testing.assert_allclose(crop.project(p), uv - [100, 50])
    with pytest.raises(ValueError):
        CAM.crop(600, 0, 600, 100)


def test_pycolmap_camera_round_trip():
    pc = to_pycolmap(CAM)
    assert pc.model == pycolmap.CameraModelId.PINHOLE
    back = from_pycolmap(pc)
    np.testing.assert_array_equal(back.K, CAM.K)
    # pycolmap projects with the same pixel convention
    p = np.array([[3.0, -2.0, 40.0]])
    np.testing.assert_allclose(pc.img_from_cam(p), CAM.project(p), atol=1e-9)


def _write_scene(root, depth_format="png16", n=3, seed=0):
    rng = np.random.default_rng(seed)
    meta = SceneMeta("scene-a", "EPSG:32632", (500000.0, 5650000.0, 0.0), "ellipsoidal",
                     depth_range=(30.0, 150.0), image_size=(48, 64), depth_format=depth_format,
                     sources={"gdem": "gdem/tile.tif"})  # fmt: skip
    cam = Camera.from_params(50.0, 50.0, 32.0, 24.0, 64, 48)
    frames = []
    with SceneWriter(root, meta) as w:
        for i in range(n):
            rec = FrameRecord(FrameRecord.make_id("seq1", i * 5), "seq1", i * 5, "dense", cam,
                              look_at(rng.normal(0, 5, 3) + [0, 0, 45], [0, 45.0, 0]),
                              45.0 + i)  # fmt: skip
            rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
            depth = np.round(rng.uniform(20, 300, (48, 64)) * 64) / 64  # representable
            depth[0, :5] = 0
            w.add_frame(rec, rgb, depth)
            frames.append((rec, rgb, depth))
    write_dataset_index(root, ["scene-a"], protocol_version="1.0")
    return meta, frames


@pytest.mark.parametrize("fmt", ["png16", "npy"])
def test_store_round_trip_bit_exact(tmp_path, fmt):
    meta, frames = _write_scene(tmp_path, fmt)
    sc = read_scene(tmp_path / "scene-a", check=True)
    assert sc.meta == meta
    assert [f.frame_id for f in sc.frames] == ["seq1_000000", "seq1_000005", "seq1_000010"]
    for rec, rgb, depth in frames:
        got = sc.frame(rec.frame_id)
        np.testing.assert_allclose(got.cam_from_world, rec.cam_from_world, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(got.camera.K, rec.camera.K)
        assert got.agl_m == rec.agl_m
        np.testing.assert_array_equal(sc.load_rgb(rec.frame_id), rgb)
        np.testing.assert_array_equal(sc.load_depth(rec.frame_id), depth.astype(np.float32))
    index, scenes = read_dataset(tmp_path)
    assert index["scenes"] == ["scene-a"] and index["protocol_version"] == "1.0"
    assert verify(tmp_path) == []


def test_pose_csv_round_trip_is_exact(tmp_path):
    _, frames = _write_scene(tmp_path)
    sc = read_scene(tmp_path / "scene-a")
    q0, t0 = qt_from_pose(frames[1][0].cam_from_world)
    q1, t1 = qt_from_pose(sc.frames[1].cam_from_world)
    np.testing.assert_array_equal(t0, t1)  # floats written with repr round-trip exactly


def test_verify_catches_flipped_byte(tmp_path):
    _write_scene(tmp_path)
    victim = tmp_path / "scene-a" / "depth" / "seq1_000005.png"
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0x01
    victim.write_bytes(bytes(data))
    problems = verify(tmp_path)
    assert len(problems) == 1 and "seq1_000005.png" in problems[0] and "checksum" in problems[0]
    with pytest.raises(StoreError, match="seq1_000005.png"):
        read_scene(tmp_path / "scene-a", check=True)


def test_missing_and_corrupt_files_are_named(tmp_path):
    _write_scene(tmp_path)
    scene = tmp_path / "scene-a"
    (scene / "rgb" / "seq1_000010.png").unlink()
    sc = read_scene(scene)
    with pytest.raises(StoreError, match="seq1_000010.png"):
        sc.load_rgb("seq1_000010")
    (scene / "depth" / "seq1_000000.png").write_bytes(b"not a png")
    with pytest.raises(StoreError, match="seq1_000000.png"):
        sc.load_depth("seq1_000000")
    (scene / "scene.json").write_text("{broken")
    with pytest.raises(StoreError, match="scene.json"):
        read_scene(scene)
    (scene / "MANIFEST.json").unlink()
    with pytest.raises(StoreError, match="MANIFEST.json"):
        read_scene(scene)


def test_interrupted_write_is_not_published(tmp_path):
    meta = SceneMeta("s", "EPSG:32632", (0.0, 0.0, 0.0), "ellipsoidal", image_size=(8, 8))
    cam = Camera.from_params(5.0, 5.0, 4.0, 4.0, 8, 8)
    with pytest.raises(RuntimeError):
        with SceneWriter(tmp_path, meta) as w:
            w.add_frame(FrameRecord("a_000000", "a", 0, "sparse", cam, np.eye(4)), None,
                        np.ones((8, 8)) * 40)  # fmt: skip
            raise RuntimeError("killed")
    assert not (tmp_path / "s" / "MANIFEST.json").exists()
    with pytest.raises(StoreError, match="not published"):
        read_scene(tmp_path / "s")
    assert not [p for p in (tmp_path / "s").rglob("*.tmp")]


def test_scene_json_is_documented_fields(tmp_path):
    _write_scene(tmp_path)
    d = json.loads((tmp_path / "scene-a" / "scene.json").read_text())
    for key in ("crs", "global_shift", "vertical_datum", "depth_range", "image_size",
                "depth_format", "depth_scale", "sources", "format_version"):  # fmt: skip
        assert key in d


def test_published_files_are_readable_by_others(tmp_path):
    import os
    import stat

    _write_scene(tmp_path)
    mode = (tmp_path / "scene-a" / "frames.csv").stat().st_mode
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(mode) == 0o666 & ~umask
