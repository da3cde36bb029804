"""``uavid3d perf loader``: loader throughput (frames/s) of the file layout and the packed HDF5
layout, on a small fake dataset at the dataset's default size (512x1024) made in a temp folder.
``ratio`` = packed / files throughput (the target is >= 2)."""

from __future__ import annotations

import tempfile
import time

import numpy as np

from .core import benchmark

__all__ = ["bench_loader"]


def bench_loader(repeat: int = 10, *, frames: int = 8, size=(512, 1024)) -> dict:
    from ..data.dataset import UAVid3D
    from ..data.fake import make_fake_dataset
    from ..data.packed import pack_dataset

    with tempfile.TemporaryDirectory(prefix="uavid3d-perf-loader-") as tmp:
        make_fake_dataset(tmp, scenes=("perf",), frames_per_sequence=frames, size=size,
                          sparse_every=0, seed=0)  # fmt: skip
        pack_dataset(tmp)
        res = {}
        for layout in ("files", "packed"):
            ds = UAVid3D(tmp, split="all", kind="all", layout=layout)
            for _ in ds:  # warm-up: page cache, lazy handle
                pass
            ts = []
            for _ in range(max(3, repeat)):
                t0 = time.perf_counter()
                for _ in ds:
                    pass
                ts.append(time.perf_counter() - t0)
            ds.close()
            res[layout] = len(ds) / float(np.median(ts))
        same = all(
            all(np.array_equal(a[k], b[k]) for k in ("image", "depth", "K"))
            for a, b in zip(UAVid3D(tmp, split="all", kind="all", layout="files"),
                            UAVid3D(tmp, split="all", kind="all", layout="packed"), strict=True)  # fmt: skip
        )
    return {
        "frames": frames,
        "image": f"{size[0]}x{size[1]}",
        "modalities": "image,depth,valid,K,cam_from_world,agl",
        "files_frames_per_s": round(res["files"], 1),
        "packed_frames_per_s": round(res["packed"], 1),
        "ratio": round(res["packed"] / res["files"], 2),
        "identical_output": bool(same),
    }


@benchmark("loader")
def _bench(repeat: int) -> dict:
    return bench_loader(max(3, repeat // 3))
