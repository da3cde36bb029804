"""Semantic labels through the chain: UAVid colour PNGs of the synthetic world -> class-index
PNGs of the published scene (same geometry as the images, nearest neighbour) -> the store's
records and verify -> the loader's ``semantic`` modality in both layouts."""

from __future__ import annotations

import csv
import json
import shutil

import cv2
import numpy as np
import pytest

from uavid3d.builder import frames as frames_stage
from uavid3d.builder.labels import warp_task
from uavid3d.builder.recipe import parse_recipe
from uavid3d.data import UAVid3D
from uavid3d.data.fake import make_fake_dataset
from uavid3d.data.packed import pack_dataset
from uavid3d.scaling.base import semantic_ground
from uavid3d.store import StoreError, read_scene, semantic, verify, write_manifest


def _raw_classes(path) -> np.ndarray:
    """A UAVid colour PNG -> class indices, by the palette written out here (independent of
    the store's lookup)."""
    rgb = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    uavid = [(0, 0, 0), (128, 0, 0), (128, 64, 128), (0, 128, 0), (128, 128, 0), (64, 0, 128),
             (192, 0, 192), (64, 64, 0)]  # fmt: skip
    out = np.full(rgb.shape[:2], 99, np.uint8)
    for i, c in enumerate(uavid):
        out[(rgb == c).all(-1)] = i
    assert (out != 99).all()
    return out


def test_published_labels_are_the_worlds_labels(tiny_world, tiny_reference):
    """The tiny build (pinhole, no distortion): every published frame's label is the raw
    Labels PNG of its source image, resized with nearest neighbour to the frame size."""
    wd, _ = tiny_reference
    scene = read_scene(wd / "dataset" / "tiny-a", check=True)
    assert scene.frames and all(r.semantic for r in scene.frames)
    H, W = scene.meta.image_size
    assert scene.meta.semantic["classes"] == list(semantic.CLASSES)
    for r in scene.frames:
        raw = _raw_classes(tiny_world / "sequences" / r.sequence / "Labels" / f"{r.index:06d}.png")
        want = cv2.resize(raw, (W, H), interpolation=cv2.INTER_NEAREST_EXACT)
        got = scene.load_semantic(r.frame_id)
        assert got.dtype == np.uint8 and got.shape == (H, W)
        np.testing.assert_array_equal(got, want)
    header = (wd / "dataset" / "tiny-a" / "frames.csv").read_text().splitlines()[0]
    assert header.endswith(",semantic") and ",agl_m," in header  # the quality columns lie between


def test_palette_round_trip_and_unknown_colours():
    idx = np.arange(8, dtype=np.uint8).repeat(3).reshape(2, 12)
    rgb = semantic.to_colors(idx)
    np.testing.assert_array_equal(rgb[0, 0], semantic.PALETTE[0])
    np.testing.assert_array_equal(semantic.from_colors(rgb), idx)
    assert semantic.CLASSES[2] == "road" and semantic.CLASSES[4] == "low_vegetation"
    np.testing.assert_array_equal(semantic_ground(idx), np.isin(idx, (2, 4)))
    assert not semantic_ground(np.array([[semantic.NONE]], np.uint8)).any()
    rgb[1, 5] = (1, 2, 3)
    with pytest.raises(StoreError, match=r"outside UAVid's palette .*\(1, 2, 3\) at x=5, y=1"):
        semantic.from_colors(rgb, name="x.png")


def _labelled_sequence(tmp_path, cam_params, W, H):
    """An image folder and a Labels folder of blocks, each image pixel the colour of its
    class, so the image path and the label path can be compared pixel for pixel."""
    rng = np.random.default_rng(3)
    idx = rng.integers(0, 8, (H // 40 + 1, W // 40 + 1)).astype(np.uint8).repeat(40, 0).repeat(40, 1)[:H, :W]
    for d in ("s/Images", "s/Labels"):
        (tmp_path / d).mkdir(parents=True)
    bgr = cv2.cvtColor(semantic.to_colors(idx), cv2.COLOR_RGB2BGR)
    for i in range(2):
        cv2.imwrite(str(tmp_path / "s" / "Images" / f"{i:06d}.png"), bgr)
    cv2.imwrite(str(tmp_path / "s" / "Labels" / "000000.png"), bgr)  # frame 1 has no label
    return parse_recipe({
        "scene": "t", "location": {"crs": "EPSG:25832", "vertical_datum": "DHHN2016"},
        "georef": {"preset": "none"}, "sequences": [{"name": "s", "images": "s/Images"}],
        "frames": {"size": [200, 400]}, "camera": {"model": "OPENCV", "params": cam_params},
    }, inputs=tmp_path)  # fmt: skip


def test_distorted_labels_follow_the_images_geometry(tmp_path):
    """Undistortion + resize: where the undistorted image holds a pure palette colour (block
    interiors), the warped label holds that colour's class; a frame without a label file has no
    ``label`` in frames.json."""
    W, H = 640, 400
    r = _labelled_sequence(tmp_path, [420.0, 420.0, 320.0, 200.0, -0.15, 0.04, 0.001, -0.0005], W, H)
    out = tmp_path / "out"
    frames_stage.main({}, r, out)
    info = json.loads((out / "frames.json").read_text())
    f0, f1 = info["frames"]
    assert f0["label"] == "labels/s/s_000000.png" and "label" not in f1
    seq = info["sequences"]["s"]
    dst = tmp_path / "sem.png"
    warp_task(str(out / f0["label"]), str(dst), seq, None, seq["camera"]["params"], (200, 400))
    lab = semantic.decode_png(dst, (200, 400))
    img = cv2.cvtColor(cv2.imread(str(out / f0["image"])), cv2.COLOR_BGR2RGB)
    pure = (img[..., None, :] == semantic.PALETTE[None, None]).all(-1)
    # Interiors only: bilinear mixes at a block edge can be a palette colour by chance
    # ((128, 128, 0) and black average to "human").
    flat = np.ones(img.shape[:2], bool)
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        same = (np.roll(img, (dy, dx), (0, 1)) == img).all(-1)
        flat &= same & np.roll(same, (-dy, -dx), (0, 1))
    hit = pure.any(-1) & flat
    assert hit.mean() > 0.5
    np.testing.assert_array_equal(lab[hit], pure.argmax(-1)[hit])
    warp_task(str(out / f0["label"]), str(tmp_path / "again.png"), seq, None, seq["camera"]["params"], (200, 400))
    assert (tmp_path / "again.png").read_bytes() == dst.read_bytes()


def test_label_of_another_size_or_colour_is_an_error(tmp_path):
    r = _labelled_sequence(tmp_path, [420.0, 420.0, 320.0, 200.0, 0, 0, 0, 0], 640, 400)
    lab = tmp_path / "s" / "Labels" / "000000.png"
    cv2.imwrite(str(lab), np.zeros((10, 20, 3), np.uint8))
    with pytest.raises(Exception, match="label image is 20x10"):
        frames_stage.main({}, r, tmp_path / "out")
    cv2.imwrite(str(lab), np.full((400, 640, 3), 7, np.uint8))
    with pytest.raises(Exception, match="outside UAVid's palette"):
        frames_stage.main({}, r, tmp_path / "out2")


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    root = tmp_path_factory.mktemp("sem")
    make_fake_dataset(root, scenes=("alpha",), sequences_per_scene=2, frames_per_sequence=3, size=(32, 64),
                      seed=2, unlabelled_every=3)  # fmt: skip
    return root


def test_unlabelled_frame_is_marked_and_loads_as_none(labelled):
    rows = list(csv.DictReader((labelled / "alpha" / "frames.csv").open()))
    marks = {r["frame_id"]: r["semantic"] for r in rows}
    assert set(marks.values()) == {"0", "1"}
    for fid, m in marks.items():
        assert (labelled / "alpha" / "semantic" / f"{fid}.png").exists() == (m == "1")
    ds = UAVid3D(labelled, split="all", kind="all", modalities=("image", "semantic"))
    for i in range(len(ds)):
        s = ds[i]
        if ds.record(i).semantic:
            assert s["semantic"].shape == (1, 32, 64) and s["semantic"].dtype == np.uint8
        else:
            assert s["semantic"] is None
    assert verify(labelled) == []


def test_datasets_without_labels_keep_their_files(tmp_path):
    make_fake_dataset(tmp_path, scenes=("alpha",), size=(16, 32))
    assert "semantic" not in (tmp_path / "alpha" / "frames.csv").read_text().splitlines()[0]
    assert "semantic" not in json.loads((tmp_path / "alpha" / "scene.json").read_text())
    s = UAVid3D(tmp_path, split="all", kind="all", modalities=("semantic",))[0]
    assert s["semantic"] is None


def test_packed_semantic_equals_files(labelled, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(labelled, root)
    pack_dataset(root)
    a = UAVid3D(root, split="all", kind="all", modalities=("semantic", "depth"), layout="files")
    b = UAVid3D(root, split="all", kind="all", modalities=("semantic", "depth"), layout="packed",
                checksum=True)  # fmt: skip
    assert b.layout_of("alpha") == "packed" and len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x["semantic"] is None) == (y["semantic"] is None)
        if x["semantic"] is not None:
            np.testing.assert_array_equal(x["semantic"], y["semantic"])
            assert x["semantic"].dtype == y["semantic"].dtype


def test_verify_catches_corrupt_labels(labelled, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(labelled, root)
    scene = root / "alpha"
    fid = next(r.frame_id for r in read_scene(scene).frames if r.semantic)
    p = scene / "semantic" / f"{fid}.png"
    data = bytearray(p.read_bytes())
    data[-20] ^= 0xFF
    p.write_bytes(bytes(data))
    assert any(str(p) in q and "checksum mismatch" in q for q in verify(root))
    # Content checks, even with a manifest that agrees: a value that is no class, a stray file.
    cv2.imwrite(str(p), np.full((32, 64), 9, np.uint8))
    unlabelled = next(r.frame_id for r in read_scene(scene).frames if not r.semantic)
    cv2.imwrite(str(scene / "semantic" / f"{unlabelled}.png"), np.zeros((32, 64), np.uint8))
    write_manifest(scene)
    problems = verify(root)
    assert any(str(p) in q and "no class index" in q for q in problems), problems
    assert any(unlabelled in q and "does not mark" in q for q in problems), problems
    with pytest.raises(StoreError, match="no class index"):
        read_scene(scene).load_semantic(fid)


def test_self_calibrated_mapping_inverts_source_to_output():
    """The label warp of a self-calibrated sequence (SfM camera at the work size, source ->
    work scale) is the inverse of the mapping the GCP observations take."""
    import pycolmap

    from uavid3d.builder.labels import output_to_source_pixels
    from uavid3d.camera import Camera

    dist = pycolmap.Camera(model="SIMPLE_RADIAL", width=320, height=200, params=[250.0, 160.0, 100.0, -0.08])
    seq = {"calibrated": False, "scale": [0.5, 0.5]}
    out_cam = Camera.from_params(240.0, 240.0, 150.0, 95.0, 300, 190)
    uv_src = np.array([[100.5, 80.25], [400.0, 300.0], [620.0, 20.0]])
    uv_out = frames_stage.source_to_output_pixels(seq, uv_src, dist, out_cam)
    back = output_to_source_pixels(seq, uv_out, out_cam.params(), dist)
    np.testing.assert_allclose(back, uv_src, atol=1e-6)
