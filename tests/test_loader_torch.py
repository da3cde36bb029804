"""The PyTorch adapter in a real DataLoader with worker processes (skipped without torch)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="PyTorch is not installed (CI installs torch==2.13.0 CPU)")

from uavid3d.data import UAVid3D  # noqa: E402
from uavid3d.data.fake import make_fake_dataset  # noqa: E402
from uavid3d.data.packed import pack_dataset  # noqa: E402
from uavid3d.data.torch import TorchDataset, make_dataloader  # noqa: E402
from uavid3d.data.transforms import Compose, RandomCrop, Resize  # noqa: E402

MODS = ("image", "depth", "valid", "K", "cam_from_world", "agl", "depth_range")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("torchds")
    make_fake_dataset(root, scenes=("alpha", "beta"), sequences_per_scene=2, frames_per_sequence=3,
                      size=(32, 64), seed=2)  # fmt: skip
    pack_dataset(root)
    return root


def _batches(root, layout, **kw):
    ds = UAVid3D(root, split="all", kind="all", modalities=MODS, layout=layout)
    loader = torch.utils.data.DataLoader(TorchDataset(ds), batch_size=3, num_workers=2, **kw)
    return list(loader)


def test_dataloader_two_workers_packed_equals_files(data):
    files = _batches(data, "files")
    packed = _batches(data, "packed", multiprocessing_context="spawn")
    assert len(files) == len(packed) == 4
    n = 0
    for a, b in zip(files, packed, strict=True):
        assert a.keys() == b.keys()
        assert a["frame"] == b["frame"] and a["scene"] == b["scene"]
        for k in MODS:
            assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
        assert a["image"].shape == (3, 3, 32, 64) and a["image"].dtype == torch.float32
        assert a["K"].dtype == torch.float64 and a["valid"].dtype == torch.bool
        n += len(a["frame"])
    assert n == 12
    # And the workers' samples are the numpy loader's samples.
    ref = UAVid3D(data, split="all", kind="all", modalities=MODS, layout="files")[4]
    np.testing.assert_array_equal(files[1]["depth"][1].numpy(), ref["depth"])


def test_forked_workers_reopen_a_handle_opened_before_the_fork(data):
    ds = UAVid3D(data, split="all", kind="all", layout="packed")
    first = ds[0]  # opens the shard's HDF5 handle in this process
    loader = torch.utils.data.DataLoader(TorchDataset(ds), batch_size=4, num_workers=2,
                                         multiprocessing_context="fork")  # fmt: skip
    batches = list(loader)
    assert torch.equal(batches[0]["depth"][0], torch.from_numpy(first["depth"]))
    assert sum(len(b["frame"]) for b in batches) == 12
    assert ds[1]["frame"] == batches[0]["frame"][1]  # the parent's handle still works


def test_random_transforms_differ_per_worker(data):
    ds = UAVid3D(data, split="all", kind="all", layout="packed",
                 transforms=Compose([RandomCrop(16, 16, seed=0), Resize(8, 8)]))  # fmt: skip
    loader = make_dataloader(ds, batch_size=1, num_workers=2, generator=torch.Generator().manual_seed(0))
    # Samples 0 and 1 go to different workers; both start from the same dataset copy, so only
    # per-worker reseeding makes their crops differ.
    k = [b["K"][0, :2, 2].numpy().round(6).tolist() for b in loader]
    assert len(k) == 12
    assert k[0] != k[1]
