"""The numpy loader: samples, both layouts, splits, transforms that keep K right, plot, errors.
Real files throughout (SceneWriter-made fake datasets, real HDF5 shards)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uavid3d.camera import Camera
from uavid3d.data import UAVid3D
from uavid3d.data.dataset import DatasetNotFoundError
from uavid3d.data.fake import make_fake_dataset
from uavid3d.data.packed import pack_dataset
from uavid3d.data.splits import make_scene_splits
from uavid3d.data.transforms import CenterCrop, Compose, Crop, RandomCrop, Resize
from uavid3d.errors import InputError
from uavid3d.store import StoreError

ALL = ("image", "depth", "valid", "K", "cam_from_world", "agl", "depth_range")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    make_fake_dataset(root, scenes=("alpha", "beta"), sequences_per_scene=2, frames_per_sequence=3,
                      size=(48, 96), seed=1)  # fmt: skip
    pack_dataset(root)
    return root


def _same(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        if isinstance(a[k], np.ndarray):
            if a[k].dtype != b[k].dtype or not np.array_equal(a[k], b[k], equal_nan=True):
                return False
        elif a[k] != b[k]:
            return False
    return True


def test_sample_contract(data):
    ds = UAVid3D(data, split="all", kind="all", modalities=ALL, layout="files")
    assert len(ds) == 12
    s = ds[0]
    assert s["image"].shape == (3, 48, 96) and s["image"].dtype == np.float32
    assert 0.0 <= s["image"].min() and s["image"].max() <= 1.0
    assert s["depth"].shape == (1, 48, 96) and s["depth"].dtype == np.float32
    assert s["valid"].dtype == bool and np.array_equal(s["valid"], s["depth"] > 0)
    assert s["K"].shape == (3, 3) and s["K"].dtype == np.float64
    assert s["cam_from_world"].shape == (4, 4)
    assert s["agl"].shape == () and 40 < float(s["agl"]) < 50
    assert list(s["depth_range"]) == [30.0, 150.0]
    assert (s["scene"], s["frame"], s["kind"]) == ("alpha", "alphaseq0_000000", "dense")
    rec = ds.record(0)
    np.testing.assert_array_equal(s["K"], rec.camera.K)
    # Only what is asked for is loaded.
    s2 = UAVid3D(data, split="all", kind="all", modalities=("K",))[0]
    assert set(s2) == {"scene", "frame", "kind", "K"}


def test_kinds_filter(data):
    dense = UAVid3D(data, split="all", kind="dense")
    sparse = UAVid3D(data, split="all", kind="sparse")
    assert len(dense) + len(sparse) == 12 and len(sparse) == 4
    assert all(s["kind"] == "sparse" for s in sparse)
    # Sparse depth: few valid pixels, never more than the dense frames.
    assert max(float(s["valid"].mean()) for s in sparse) < 0.1


def test_packed_and_files_identical(data):
    f = UAVid3D(data, split="all", kind="all", modalities=ALL, layout="files")
    p = UAVid3D(data, split="all", kind="all", modalities=ALL, layout="packed")
    assert {f.layout_of(s) for s in ("alpha", "beta")} == {"files"}
    assert {p.layout_of(s) for s in ("alpha", "beta")} == {"packed"}
    assert f.frames == p.frames
    for a, b in zip(f, p, strict=True):
        assert _same(a, b), a["frame"]


def test_npy_depth_layout_identical(tmp_path):
    make_fake_dataset(tmp_path, scenes=("gamma",), frames_per_sequence=2, size=(16, 32),
                      depth_format="npy", seed=3)  # fmt: skip
    pack_dataset(tmp_path)
    f = UAVid3D(tmp_path, split="all", kind="all", layout="files")
    p = UAVid3D(tmp_path, split="all", kind="all", layout="packed")
    assert all(_same(a, b) for a, b in zip(f, p, strict=True))


def test_packed_only_and_stale_shard(data, tmp_path):
    # A shard is self-contained: the loader reads it without the scene folders.
    (tmp_path / "packed").mkdir()
    for s in ("alpha", "beta"):
        os.link(data / "packed" / f"{s}.h5", tmp_path / "packed" / f"{s}.h5")
    (tmp_path / "dataset.json").write_text((data / "dataset.json").read_text())
    only = UAVid3D(tmp_path, split="all", kind="all")
    ref = UAVid3D(data, split="all", kind="all", layout="files")
    assert _same(only[3], ref[3])
    # A shard older than its scene is refused, naming the fix.
    stale = tmp_path / "stale"
    make_fake_dataset(stale, scenes=("alpha",), frames_per_sequence=2, size=(16, 32), seed=4)
    pack_dataset(stale)
    make_fake_dataset(stale, scenes=("alpha",), frames_per_sequence=3, size=(16, 32), seed=5)
    with pytest.raises(StoreError, match="stale shard.*uavid3d pack"):
        UAVid3D(stale, split="all", layout="packed")
    assert len(pack_dataset(stale)) == 1  # repacks the changed scene
    assert len(UAVid3D(stale, split="all", kind="all", layout="packed")) == 3


def test_missing_root_says_how_to_get_data(tmp_path):
    with pytest.raises(DatasetNotFoundError, match="does not exist.*uavid3d build RECIPE.*uavid3d demo.*uavid3d pack"):
        UAVid3D(tmp_path / "nope")
    with pytest.raises(DatasetNotFoundError, match="no dataset.json"):
        UAVid3D(tmp_path)
    assert issubclass(DatasetNotFoundError, InputError)  # the CLI prints it and exits 2


def test_missing_shard_and_bad_arguments(data, tmp_path):
    make_fake_dataset(tmp_path, scenes=("solo",), frames_per_sequence=1, size=(8, 16))
    with pytest.raises(StoreError, match="missing packed shard.*uavid3d pack"):
        UAVid3D(tmp_path, split="all", layout="packed")
    with pytest.raises(InputError, match="kind"):
        UAVid3D(data, kind="nope")
    with pytest.raises(InputError, match="unknown modalities"):
        UAVid3D(data, modalities=("image", "normals"))


def test_splits(data, tmp_path):
    out = tmp_path / "splits"
    make_scene_splits(data, {"alpha": "train", "beta": "test"}, out, title="t", command="c")
    tr = UAVid3D(data, split="train", kind="all", splits=out)
    te = UAVid3D(data, split="test", kind="all", splits=out)
    assert {s for s, _ in tr.frames} == {"alpha"} and {s for s, _ in te.frames} == {"beta"}
    assert len(UAVid3D(data, split="val", splits=out)) == 0
    # Frame lists are found in ROOT/splits by default and by path.
    assert len(UAVid3D(data, split=str(out / "train_files.txt"), kind="all")) == 6
    with pytest.raises(InputError, match="no train_files.txt.*uavid3d splits make"):
        UAVid3D(data, split="train")
    bad = tmp_path / "bad_files.txt"
    bad.write_text("alpha alphaseq0_000000\nalpha alphaseq9_000000\n")
    with pytest.raises(InputError, match="not in the dataset.*splits check"):
        UAVid3D(data, split=str(bad))


def test_plot(data, tmp_path):
    ds = UAVid3D(data, split="all")
    s = ds[0]
    fig = ds.plot(s, prediction=s["depth"] * 1.1)
    assert len(fig.axes) >= 4
    fig.savefig(tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"


# -- transforms keep K right --------------------------------------------------------------------
def _sample(H, W, seed=0):
    rng = np.random.default_rng(seed)
    cam = Camera.from_params(0.8 * W, 0.8 * W, W / 2 + 1.3, H / 2 - 0.7, W, H)
    depth = rng.uniform(30, 150, (1, H, W)).astype(np.float32)
    depth[0, rng.random((H, W)) < 0.2] = 0
    return {"image": rng.random((3, H, W), dtype=np.float32), "depth": depth, "valid": depth > 0,
            "K": cam.K.copy(), "scene": "s", "frame": "f"}  # fmt: skip


@settings(max_examples=25, deadline=None)
@given(H=st.integers(8, 40), W=st.integers(8, 40), h=st.integers(4, 60), w=st.integers(4, 60))
def test_resize_keeps_rays(H, W, h, w):
    s = _sample(H, W)
    r = Resize(h, w)(s)
    assert r["image"].shape == (3, h, w) and r["depth"].shape == (1, h, w)
    assert np.array_equal(r["valid"], r["depth"] > 0)
    # A resized pixel centre u' sees the ray of the original continuous position u = u' * W / w.
    u2, v2 = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    K0, K1 = s["K"], r["K"]
    x_new = (u2 - K1[0, 2]) / K1[0, 0]
    x_old = (u2 * W / w - K0[0, 2]) / K0[0, 0]
    y_new = (v2 - K1[1, 2]) / K1[1, 1]
    y_old = (v2 * H / h - K0[1, 2]) / K0[1, 1]
    np.testing.assert_allclose(x_new, x_old, atol=1e-12)
    np.testing.assert_allclose(y_new, y_old, atol=1e-12)
    # Nearest-neighbour depth never invents values.
    assert np.isin(r["depth"], s["depth"]).all()


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_crop_backprojects_the_same_points(data):
    H, W = data.draw(st.integers(8, 40)), data.draw(st.integers(8, 40))
    h, w = data.draw(st.integers(1, H)), data.draw(st.integers(1, W))
    y0, x0 = data.draw(st.integers(0, H - h)), data.draw(st.integers(0, W - w))
    s = _sample(H, W, seed=H * W)
    c = Crop(x0, y0, h, w)(s)
    cam0, cam1 = Camera(s["K"], W, H), Camera(c["K"], w, h)
    mask = np.zeros((H, W), bool)
    mask[y0 : y0 + h, x0 : x0 + w] = True
    np.testing.assert_allclose(cam1.backproject(c["depth"][0]), cam0.backproject(s["depth"][0], mask=mask),
                               atol=1e-9)  # fmt: skip


def test_center_random_crop_and_compose():
    s = _sample(32, 48)
    c = CenterCrop(16, 16)(s)
    np.testing.assert_array_equal(c["depth"], s["depth"][:, 8:24, 16:32])
    t = Compose([RandomCrop(20, 20, seed=7), Resize(10, 10)])
    a, b = t(s), Compose([RandomCrop(20, 20, seed=7), Resize(10, 10)])(s)
    assert _same(a, b) and a["image"].shape == (3, 10, 10)
    t.reseed(3)
    draws = {tuple(np.round(t(s)["K"][:2, 2], 6)) for _ in range(8)}
    assert len(draws) > 1
    with pytest.raises(ValueError, match="leaves"):
        Crop(40, 0, 10, 10)(s)


def test_transforms_in_dataset(data):
    ds = UAVid3D(data, split="all", kind="all", transforms=Compose([Resize(24, 48), CenterCrop(16, 32)]))
    s = ds[1]
    assert s["image"].shape == (3, 16, 32) and s["depth"].shape == (1, 16, 32)
    ref = UAVid3D(data, split="all", kind="all")[1]
    K = Camera(ref["K"], 96, 48).resize(48, 24).crop(8, 4, 32, 16).K
    np.testing.assert_allclose(s["K"], K)


def test_loader_without_torch(data):
    """The loader imports and works with torch unimportable (as on a machine without it)."""
    code = textwrap.dedent(f"""
        import sys
        sys.modules["torch"] = None  # any `import torch` now raises ImportError
        import numpy as np
        from uavid3d.data import UAVid3D, Resize
        ds = UAVid3D({str(data)!r}, split="all", kind="all", transforms=Resize(24, 48))
        n = sum(1 for s in ds if s["image"].shape == (3, 24, 48))
        packed = UAVid3D({str(data)!r}, split="all", kind="all", layout="packed")
        assert all(np.array_equal(a["depth"], b["depth"]) for a, b in zip(packed, UAVid3D({str(data)!r}, split="all", kind="all", layout="files")))
        try:
            import uavid3d.data.torch
        except ImportError as e:
            msg = str(e)
        else:
            msg = "imported"
        print({{"n": n, "torch_loaded": any(m == "torch" or m.startswith("torch.") for m, v in sys.modules.items() if v is not None), "msg": msg}})
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    res = eval(out.stdout.strip().splitlines()[-1])
    assert res["n"] == 12 and res["torch_loaded"] is False
    assert "needs PyTorch" in res["msg"] and "works without it" in res["msg"]


def test_dataset_json_errors(tmp_path):
    (tmp_path / "dataset.json").write_text("{not json")
    with pytest.raises(StoreError, match="not valid JSON"):
        UAVid3D(tmp_path, split="all")
    (tmp_path / "dataset.json").write_text(json.dumps({"scenes": ["ghost"]}))
    with pytest.raises(StoreError, match="scene folder missing"):
        UAVid3D(tmp_path, split="all")


def test_loader_benchmark_layouts_agree_at_default_size():
    """`uavid3d perf loader` at the dataset's default size (512x1024), on a small fake dataset:
    both layouts give the same samples and both throughputs are reported (the packed / files
    ratio is a benchmark figure, read from `uavid3d perf loader`, not asserted here)."""
    from uavid3d.perf.loader import bench_loader

    res = bench_loader(repeat=3, frames=4)
    assert res["identical_output"] is True and res["image"] == "512x1024"
    assert res["files_frames_per_s"] > 0 and res["packed_frames_per_s"] > 0 and res["ratio"] > 0, res


# -- per-frame checksums of packed shards ----------------------------------------------------------
def _flip_depth_byte(shard, row: int, at: int = 100) -> None:
    """Flip one byte inside the stored depth chunk of frame ``row`` (found through the chunk
    index, so it is data, not metadata)."""
    import h5py

    with h5py.File(shard, "r") as f:
        off = f["depth"].id.get_chunk_info_by_coord((row, 0, 0)).byte_offset
    with open(shard, "r+b") as fh:
        fh.seek(off + at)
        b = fh.read(1)
        fh.seek(off + at)
        fh.write(bytes([b[0] ^ 0xFF]))


@pytest.mark.parametrize("compression", ["none", "gzip"])
def test_flipped_byte_in_shard_reported_by_loader_and_pack_verify(tmp_path, compression, capsys):
    import argparse

    from uavid3d.cli.data import register

    make_fake_dataset(tmp_path, scenes=("alpha",), sequences_per_scene=1, frames_per_sequence=3,
                      size=(48, 96), seed=2)  # fmt: skip
    shard = pack_dataset(tmp_path, compression=compression)[0]
    clean = [s["depth"] for s in UAVid3D(tmp_path, split="all", kind="all", layout="files")]

    def cli(*argv):
        p = argparse.ArgumentParser()
        register(p.add_subparsers())
        a = p.parse_args(["pack", *argv])
        return a.func(a)

    assert cli("--verify", str(tmp_path)) == 0 and "ok: 1 shard(s), 0 problem(s)" in capsys.readouterr().out
    fid = UAVid3D(tmp_path, split="all", kind="all").frames[1][1]
    _flip_depth_byte(shard, 1)
    assert cli("--verify", str(tmp_path)) == 1
    out = capsys.readouterr().out
    assert f"FAIL {shard}: frame {fid}: depth" in out and "1 problem(s)" in out
    ds = UAVid3D(tmp_path, split="all", kind="all", layout="packed", checksum=True)
    assert np.array_equal(ds[0]["depth"], clean[0])  # the other frames still read
    with pytest.raises(StoreError, match=f"{shard}: frame {fid}: depth"):
        ds[1]
    if compression == "none":  # without the check the flipped byte loads as a wrong depth
        silent = UAVid3D(tmp_path, split="all", kind="all", layout="packed")[1]["depth"]
        assert not np.array_equal(silent, clean[1])


def test_format1_shard_is_refused_and_repacked(tmp_path):
    import h5py

    make_fake_dataset(tmp_path, scenes=("alpha",), sequences_per_scene=1, frames_per_sequence=2,
                      size=(24, 48), seed=3)  # fmt: skip
    shard = pack_dataset(tmp_path)[0]
    with h5py.File(shard, "a") as f:
        f.attrs["format"] = "uavid3d-packed/1"
        del f["rgb_sha256"]
    with pytest.raises(StoreError, match="format 'uavid3d-packed/2'.*--overwrite"):
        UAVid3D(tmp_path, split="all", kind="all", layout="packed")
    pack_dataset(tmp_path)  # not current: repacked without --overwrite
    assert len(UAVid3D(tmp_path, split="all", kind="all", layout="packed", checksum=True)) == 2
