"""The stages one by one, on small inputs made here: frame sampling from image folders and
videos, undistortion with K updated, sparse depth on a synthetic pycolmap reconstruction, the
SfM pairing and the local vocabulary tree (loop closure without any download)."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pycolmap
import pytest
from test_build_support import synthetic_reconstruction

from uavid3d.builder import frames as frames_stage
from uavid3d.builder import sparse as sparse_stage
from uavid3d.builder.recipe import parse_recipe
from uavid3d.builder.sfm import sequential_pairs
from uavid3d.camera import Camera, from_pycolmap, pose_from_pycolmap
from uavid3d.project import project_points


def recipe_for(tmp_path, sequences, **extra):
    d = {"scene": "t", "location": {"crs": "EPSG:25832", "vertical_datum": "DHHN2016", "global_shift": [0, 0, 0]},
         "sequences": sequences, "georef": {"preset": "none"}, **extra}  # fmt: skip
    return parse_recipe(d, path=tmp_path / "r.yaml", inputs=tmp_path)


def texture(rng, h, w):
    return cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), (3, 3), 0)


def test_image_folder_sampling_kinds_and_resize(tmp_path):
    rng = np.random.default_rng(0)
    d = tmp_path / "seqA" / "Images"
    d.mkdir(parents=True)
    for i in range(12):
        cv2.imwrite(str(d / f"{i:06d}.png"), texture(rng, 90, 160))
    (tmp_path / "masks" / "seqA").mkdir(parents=True)
    horizon = np.full((90, 160), 255, np.uint8)
    horizon[:30] = 0
    cv2.imwrite(str(tmp_path / "masks" / "seqA" / "000003.png"), horizon)
    r = recipe_for(tmp_path, [{"name": "seqA", "images": "seqA/Images"}],
                   frames={"size": [64, 128], "source_fps": 6.0, "sample_fps": 2.0, "dense_every": 2},
                   camera={"model": "PINHOLE", "params": [150.0, 150.0, 80.0, 45.0]},
                   masks="masks/{sequence}")  # fmt: skip
    out = tmp_path / "out"
    frames_stage.main({}, r, out)
    info = json.loads((out / "frames.json").read_text())
    assert [f["index"] for f in info["frames"]] == [0, 3, 6, 9]
    assert [f["kind"] for f in info["frames"]] == ["dense", "sparse", "dense", "sparse"]
    assert info["frames"][1]["frame_id"] == "seqA_000003" and info["frames"][1]["time_s"] == 0.5
    img = cv2.imread(str(out / info["frames"][0]["image"]))
    assert img.shape == (64, 128, 3)
    assert [("mask" in f) for f in info["frames"]] == [False, True, False, False]
    m = cv2.imread(str(out / info["frames"][1]["mask"]), cv2.IMREAD_GRAYSCALE)
    assert m.shape == (64, 128) and (m[:20] == 0).all() and (m[23:] == 255).all()
    K = info["sequences"]["seqA"]["camera"]["params"]
    assert np.allclose(K, [150 * 128 / 160, 150 * 64 / 90, 80 * 128 / 160, 45 * 64 / 90])


def test_video_frames_are_streamed_in_order(tmp_path):
    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (96, 64))
    for i in range(20):
        vw.write(np.full((64, 96, 3), 10 * i, np.uint8))  # frame number in the grey level
    vw.release()
    r = recipe_for(tmp_path, [{"name": "v1", "video": "clip.avi", "step": 5}], frames={"size": [32, 48]})
    out = tmp_path / "out"
    frames_stage.main({}, r, out)
    info = json.loads((out / "frames.json").read_text())
    assert [f["index"] for f in info["frames"]] == [0, 5, 10, 15]
    assert info["sequences"]["v1"]["source_fps"] == pytest.approx(10.0)
    for f in info["frames"]:
        assert f["source"] == f"clip.avi#{f['index']}"
        grey = cv2.imread(str(out / f["image"])).mean()
        assert abs(grey - 10 * f["index"]) < 4
    assert info["sequences"]["v1"]["image_size"] == [32, 48]  # self-calibrating: aspect kept


def test_undistortion_moves_points_where_the_new_K_says(tmp_path):
    """A dot drawn at the distorted projection of a ray lands, after undistortion and resizing,
    at K_out applied to the same ray; source_to_output_pixels agrees."""
    W, H = 640, 400
    cam = pycolmap.Camera(model="OPENCV", width=W, height=H, params=[420.0, 420.0, 320.0, 200.0, -0.15, 0.04, 0.001, -0.0005])
    rays = np.array([[0.45, -0.30], [-0.5, 0.25], [0.1, 0.05]])
    img = np.full((H, W, 3), 40, np.uint8)
    uv_d = np.asarray(cam.img_from_cam(np.c_[rays, np.ones(3)]))
    for u, v in uv_d:
        cv2.circle(img, (int(round(u - 0.5)), int(round(v - 0.5))), 4, (255, 255, 255), -1)
    d = tmp_path / "s" / "Images"
    d.mkdir(parents=True)
    cv2.imwrite(str(d / "000000.png"), img)
    r = recipe_for(tmp_path, [{"name": "s", "images": "s/Images"}], frames={"size": [200, 400]},
                   camera={"model": "OPENCV", "params": list(cam.params)})  # fmt: skip
    out = tmp_path / "out"
    frames_stage.main({}, r, out)
    info = json.loads((out / "frames.json").read_text())
    out_cam = Camera.from_params(*info["sequences"]["s"]["camera"]["params"], 400, 200)
    und = cv2.imread(str(out / info["frames"][0]["image"]), cv2.IMREAD_GRAYSCALE).astype(float)
    want = np.c_[out_cam.fx * rays[:, 0] + out_cam.cx, out_cam.fy * rays[:, 1] + out_cam.cy]
    mapped = frames_stage.source_to_output_pixels(info["sequences"]["s"], uv_d, output_camera=out_cam)
    assert np.allclose(mapped, want, atol=1e-6)
    for u, v in want:
        y0, x0 = int(v), int(u)
        win = und[y0 - 5:y0 + 6, x0 - 5:x0 + 6]
        wy, wx = np.mgrid[y0 - 5:y0 + 6, x0 - 5:x0 + 6] + 0.5
        m = np.clip(win - 40, 0, None)
        assert abs((m * wx).sum() / m.sum() - u) < 0.7 and abs((m * wy).sum() / m.sum() - v) < 0.7


def test_sparse_depth_on_a_synthetic_reconstruction(tmp_path):
    rec = synthetic_reconstruction(6, 400)
    for pid in sorted(rec.points3D)[:50]:  # points the reprojection-error filter drops
        rec.points3D[pid].error = 3.0
    (tmp_path / "georeg" / "model").mkdir(parents=True)
    rec.write_binary(str(tmp_path / "georeg" / "model"))
    frames = [{"frame_id": f"s_{k:06d}", "sequence": "s", "index": k, "kind": "sparse",
               "image": f"images/{rec.images[i].name}"} for k, i in enumerate(sorted(rec.reg_image_ids()))]  # fmt: skip
    (tmp_path / "frames" / "masks").mkdir(parents=True)
    mask = np.full((240, 320), 255, np.uint8)
    mask[:, :160] = 0  # a horizon-like mask on frame 1: no labels on the left half
    cv2.imwrite(str(tmp_path / "frames" / "masks" / "s_000001.png"), mask)
    frames[1]["mask"] = "masks/s_000001.png"
    (tmp_path / "frames" / "frames.json").write_text(json.dumps({"size": [240, 320], "sequences": {}, "frames": frames}))
    out = tmp_path / "sparse"
    sparse_stage.main({"min_track_length": 3, "max_reproj_error": 1.0}, tmp_path / "frames", tmp_path / "georeg", out)
    summary = json.loads((out / "sparse.json").read_text())
    assert summary["points"] == 350
    pts = np.load(out / "points.npy")
    for k, iid in enumerate(sorted(rec.reg_image_ids())):
        im = rec.images[iid]
        d = np.load(out / "depth" / f"s_{k:06d}.npy")
        cam = from_pycolmap(rec.cameras[im.camera_id])
        T = pose_from_pycolmap(im.cam_from_world())
        want = project_points(pts, cam, T)  # the shared projector, unchanged
        if k == 1:
            assert (want[:, :160] > 0).any() and not (d[:, :160] > 0).any()
            want[:, :160] = 0
        assert np.array_equal(d, want)
        assert d.dtype == np.float32 and (d > 0).sum() == summary["frames"][f"s_{k:06d}"]["pixels"]
        # A labelled pixel holds the z-depth of the nearest point that projects there.
        pc = pts @ T[:3, :3].T + T[:3, 3]
        pc = pc[pc[:, 2] > 0]
        uv = np.floor(cam.project(pc)).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 320) & (uv[:, 1] >= 0) & (uv[:, 1] < 240)
        lab = d[uv[inside, 1], uv[inside, 0]]
        z = pc[inside, 2].astype(np.float32)
        hit = lab > 0
        assert hit.mean() > (0.25 if k == 1 else 0.5) and np.all(lab[hit] <= z[hit] * (1 + 1e-6))
        assert np.mean(np.isclose(lab[hit], z[hit], rtol=1e-6)) > 0.9


def test_sequential_pairs_stay_inside_sequences():
    pairs = sequential_pairs({"a": [f"a{i}" for i in range(10)], "b": ["b0", "b1", "b2"]}, overlap=3, quadratic=True)
    assert ("a0", "a3") in pairs and ("a0", "a4") in pairs and ("a0", "a5") not in pairs
    assert all(x[0] == y[0] for x, y in pairs)
    assert ("b0", "b2") in pairs and len(set(pairs)) == len(pairs)


def test_local_vocab_tree_loop_closure_does_not_download(tmp_path):
    """Retrieval with a vocabulary tree built from the scene's own features, in a child process:
    if pycolmap tried to fetch a tree it would abort (no network) and the child would die."""
    rng = np.random.default_rng(1)
    base = texture(rng, 300, 400)
    d = tmp_path / "img"
    d.mkdir()
    for i in range(6):  # overlapping crops of one texture
        cv2.imwrite(str(d / f"f{i}.png"), base[20 * i:20 * i + 200, 30 * i:30 * i + 250])
    code = f"""
import pycolmap, pathlib
from uavid3d.builder.sfm import build_vocab_tree, _BASE
from uavid3d.builder.sfm_match import match_task
db = "{tmp_path}/db.db"
pycolmap.Database.open(db).close()
names = sorted(p.name for p in pathlib.Path("{d}").glob("*.png"))
pycolmap.import_images(db, "{d}", image_names=names)
pycolmap.extract_features(db, "{d}", image_names=names, device=pycolmap.Device.cpu)
build_vocab_tree(pathlib.Path(db), pathlib.Path("{tmp_path}/tree.bin"), words=64, seed=0)
pathlib.Path("{tmp_path}/pairs.txt").write_text("f0.png f1.png\\n")
n = match_task(db, "{tmp_path}/pairs.txt", "{tmp_path}/tree.bin", dict(_BASE, retrieval_images=5), "{tmp_path}/log.txt")
print("verified", n)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert int(r.stdout.split("verified")[1]) > 1  # retrieval added pairs beyond the one listed
    assert "Generating image pairs with vocabulary tree" in (tmp_path / "log.txt").read_text()


def test_vocab_tree_is_the_same_tree_every_time(tiny_reference, tmp_path):
    """The retrieval tree decides which pairs are matched: built again from the reference
    build's database, it is the reference's file byte for byte, every time (on two threads
    faiss k-means gave another tree in 4 of 12 builds on a loaded machine, and with it another
    model)."""
    from uavid3d.builder.sfm import build_vocab_tree

    sfm = tiny_reference[0] / "build" / "tiny-a" / "sfm"
    want = (sfm / "vocab_tree.bin").read_bytes()
    for i in range(8):
        out = build_vocab_tree(sfm / "database.db", tmp_path / f"tree{i}.bin", words=4096, seed=0)
        assert out.read_bytes() == want, f"build {i} gave another tree"
