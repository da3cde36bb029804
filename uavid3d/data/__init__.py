"""Loading the dataset from training code (``docs/conventions.md`` for units and frames).

* :class:`UAVid3D` -- the dataset class (numpy samples; no torch needed to import it).
* :mod:`uavid3d.data.transforms` -- resize / crop transforms that keep ``K`` right.
* :mod:`uavid3d.data.packed` -- optional packed HDF5 shard per scene (``uavid3d pack``).
* :mod:`uavid3d.data.splits` -- split frame lists (``uavid3d splits make|check``).
* :mod:`uavid3d.data.torch` -- the PyTorch adapter (imports torch; import it explicitly).

Example::

    from uavid3d.data import UAVid3D, Compose, Resize, RandomCrop
    ds = UAVid3D("data/uavid3d", split="train", kind="dense",
                 transforms=Compose([RandomCrop(448, 896), Resize(224, 448)]))
    s = ds[0]          # {"image": (3,H,W) float32, "depth": (1,H,W) metres, "K": (3,3), ...}
    ds.plot(s).savefig("sample.png")

    from uavid3d.data.torch import make_dataloader   # needs torch
    loader = make_dataloader(ds, batch_size=8, num_workers=4, shuffle=True)

Names are resolved lazily (PEP 562) so that ``uavid3d --help`` and the CLI registration do not
pay for OpenCV/h5py imports.
"""

from __future__ import annotations

import importlib

__all__ = [
    "UAVid3D",
    "DatasetNotFoundError",
    "MODALITIES",
    "DEFAULT_MODALITIES",
    "plot",
    "Compose",
    "Resize",
    "Crop",
    "CenterCrop",
    "RandomCrop",
    "pack_scene",
    "pack_dataset",
    "read_split",
]

_LAZY = {
    "UAVid3D": "dataset",
    "DatasetNotFoundError": "dataset",
    "MODALITIES": "dataset",
    "DEFAULT_MODALITIES": "dataset",
    "plot": "plot",
    "Compose": "transforms",
    "Resize": "transforms",
    "Crop": "transforms",
    "CenterCrop": "transforms",
    "RandomCrop": "transforms",
    "pack_scene": "packed",
    "pack_dataset": "packed",
    "read_split": "splits",
}


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'uavid3d.data' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{mod}", __name__), name)


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
