"""PyTorch adapter: :class:`TorchDataset` wraps a :class:`uavid3d.data.UAVid3D` so that a
``torch.utils.data.DataLoader`` (any ``num_workers``) batches its samples as tensors.

Importing this module imports torch; :mod:`uavid3d.data` itself never does. Each worker gets
a copy of the dataset (fork or spawn); packed shards reopen lazily in the worker, and random
transforms are reseeded per worker by :func:`worker_init_fn` (otherwise forked workers would
draw the same crops).
"""

from __future__ import annotations

import numpy as np

try:
    import torch
    from torch.utils.data import DataLoader, Dataset
except ImportError as e:  # pragma: no cover - exercised by the torch-absent test
    raise ImportError(
        "uavid3d.data.torch needs PyTorch (`pip install torch`, or `pip install uavid3d[torch]`);"
        " the numpy loader uavid3d.data.UAVid3D works without it"
    ) from e

__all__ = ["TorchDataset", "to_tensors", "worker_init_fn", "make_dataloader"]


def to_tensors(sample: dict) -> dict:
    """numpy arrays -> tensors (sharing memory where possible); strings stay strings."""
    out = {}
    for k, v in sample.items():
        if isinstance(v, np.ndarray):
            out[k] = torch.from_numpy(np.ascontiguousarray(v))
        else:
            out[k] = v
    return out


class TorchDataset(Dataset):
    """A map-style torch dataset over a uavid3d dataset (or anything with ``__len__`` and
    ``__getitem__`` returning numpy sample dicts)."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, idx: int) -> dict:
        return to_tensors(self.dataset[int(idx)])


def worker_init_fn(worker_id: int) -> None:
    """Reseed the random transforms of this worker's dataset copy from torch's worker seed."""
    info = torch.utils.data.get_worker_info()
    if info is None:
        return
    ds = info.dataset
    inner = getattr(ds, "dataset", ds)
    t = getattr(inner, "transforms", None)
    if t is not None and hasattr(t, "reseed"):
        t.reseed(int(info.seed % (2**32)))


def make_dataloader(dataset, batch_size: int = 1, *, num_workers: int = 0, shuffle: bool = False,
                    **kwargs) -> DataLoader:  # fmt: skip
    """A ``DataLoader`` over ``dataset`` (a ``UAVid3D`` or a ``TorchDataset``) with the worker
    seeding above; extra keyword arguments go to ``DataLoader``."""
    if not isinstance(dataset, Dataset):
        dataset = TorchDataset(dataset)
    kwargs.setdefault("worker_init_fn", worker_init_fn)
    if num_workers > 0:
        kwargs.setdefault("persistent_workers", False)
    return DataLoader(dataset, batch_size=batch_size, num_workers=num_workers, shuffle=shuffle,
                      **kwargs)  # fmt: skip
