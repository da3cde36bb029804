"""``uavid3d predict``: a dataset split through a depth model into a benchmark submission.

The frames of ``split`` (``val``, ``test``, or ``all`` = val + test; a dataset without split
lists: all = every frame) go through a :class:`uavid3d.models.Predictor` in batches of frames of
one size. Each prediction is written at the frame's size as ``OUT/<scene>/<frame_id>.npy``
(float32), atomically, so a stopped run resumes where it stopped: frames whose file exists
with the right shape are skipped. ``OUT/submission.yaml`` (the layout of
:mod:`uavid3d.bench.submission`) names the method, the model, its prediction kind, the scaling
methods to score it with, the protocol version, the model revision, device and precision; the
description records the split and batch size. ``uavid3d submit validate OUT --data ROOT`` (with the same
``--split`` for val / test) then passes and ``submit evaluate`` scores it.
"""

from __future__ import annotations

import datetime as _dt
import io
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .. import PROTOCOL_VERSION
from ..errors import InputError
from .submission_format import PREDICTION_KINDS, YAML_NAME

__all__ = ["predict", "PredictSummary", "DEFAULT_SCALING", "PREDICT_SPLITS"]

log = logging.getLogger(__name__)

PREDICT_SPLITS = ("val", "test", "all")
# What a submission is scored with unless --scaling says otherwise.
DEFAULT_SCALING = {
    "relative-disparity": ["tandepth", "camera-height", "reference-lsq"],
    "relative-depth": ["tandepth", "camera-height", "reference-lsq"],
    "metric-depth": ["none", "tandepth", "reference-median"],
}


@dataclass
class PredictSummary:
    out: str
    split: str
    frames: int  # in the split
    predicted: int  # by this run
    skipped: int  # already in OUT
    seconds: float
    frames_per_s: float
    kind: str
    model: str
    revision: str
    device: str
    precision: str

    def to_json(self) -> dict:
        return asdict(self)


def _datasets(data_root, split: str, splits):
    """The loaders whose frames make up ``split`` (one, or val and test for ``all``)."""
    from ..data.dataset import UAVid3D
    from ..data.splits import resolve_split_file

    if split not in PREDICT_SPLITS:
        raise InputError(f"split must be one of {PREDICT_SPLITS}, got {split!r}")
    mods = ("image",)
    if split != "all":
        return [UAVid3D(data_root, split=split, kind="all", modalities=mods, splits=splits)]
    every = UAVid3D(data_root, split="all", kind="all", modalities=mods, splits=splits)
    try:
        for s in ("val", "test"):
            resolve_split_file(every.root, every.index, s, splits)
    except InputError:
        log.info("%s: no val/test split lists; 'all' is every frame of the dataset", data_root)
        return [every]
    return [UAVid3D(data_root, split=s, kind="all", modalities=mods, splits=splits)
            for s in ("val", "test")]  # fmt: skip


def _todo(datasets, out: Path) -> tuple[list[tuple], int]:
    """``[(dataset, index, scene, frame_id, (H, W)), ...]`` still to predict, and the total."""
    seen, todo = set(), []
    for ds in datasets:
        for i, (scene, fid) in enumerate(ds.frames):
            if (scene, fid) in seen:
                continue
            seen.add((scene, fid))
            shape = tuple(ds.scene_meta(scene).image_size)
            if not _done(out / scene / f"{fid}.npy", shape):
                todo.append((ds, i, scene, fid, shape))
    return todo, len(seen)


def _done(path: Path, shape) -> bool:
    """A prediction already written (writes are atomic, so an existing file is whole)."""
    if not path.exists():
        return False
    try:
        a = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError):
        return False
    return a.shape == tuple(shape) and a.dtype == np.float32


def _batches(todo, size: int):
    """Consecutive runs of at most ``size`` frames of one shape."""
    batch = []
    for item in todo:
        if batch and (len(batch) == size or batch[-1][4] != item[4]):
            yield batch
            batch = []
        batch.append(item)
    if batch:
        yield batch


def _rgb(ds, i) -> tuple[np.ndarray, float]:
    """The frame as (H, W, 3) uint8 (the loader's float image, exactly undone) and its fx."""
    img = ds[i]["image"]
    rgb = np.rint(img.transpose(1, 2, 0) * np.float32(255.0)).astype(np.uint8)
    return rgb, float(ds.record(i).camera.K[0, 0])


def _npy_bytes(a: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, np.ascontiguousarray(a, np.float32), allow_pickle=False)
    return b.getvalue()


def _meta(predictor, *, method, scaling, split, batch_size) -> dict:
    return {
        "method": method,
        "model": predictor.model_id,
        "model_revision": predictor.revision,
        "prediction_kind": predictor.kind,
        "scaling": list(scaling),
        "protocol_version": PROTOCOL_VERSION,
        "device": predictor.device,
        "precision": predictor.precision,
        "description": f"uavid3d predict: split {split}, batch size {batch_size}",
        "date": _dt.date.today().isoformat(),
    }


def _identity(meta: dict) -> tuple:
    return meta.get("model"), meta.get("prediction_kind"), meta.get("model_revision")


def _write_meta(out: Path, meta: dict) -> None:
    """``submission.yaml``; an existing one must be of the same model, revision and kind."""
    import yaml

    from ..store import atomic_write_bytes

    path = out / YAML_NAME
    if path.exists():
        old = yaml.safe_load(path.read_text()) or {}
        if _identity(old) != _identity(meta):
            raise InputError(f"{out} holds predictions of another model or revision "
                             f"({old.get('model')!r}, {old.get('prediction_kind')!r}); "
                             f"use a new --out or remove it")  # fmt: skip
    atomic_write_bytes(path, yaml.safe_dump(meta, sort_keys=False).encode())


def predict(data_root, split: str, model, out, *, batch_size: int = 4, device: str = "auto",
            kind: str | None = None, method: str | None = None, scaling=None, splits=None,
            progress: bool = True) -> PredictSummary:  # fmt: skip
    """Predict every frame of ``split`` of the dataset at ``data_root`` with ``model`` (a
    :class:`uavid3d.models.Predictor`, or a folder / cached hub id of a ``transformers``
    depth-estimation checkpoint) into the submission folder ``out`` (module docstring)."""
    from tqdm import tqdm

    from ..store import atomic_write_bytes

    if batch_size < 1:
        raise InputError(f"batch size must be >= 1, got {batch_size}")
    datasets = _datasets(data_root, split, splits)
    if isinstance(model, (str, Path)):
        from ..models import load_predictor

        model = load_predictor(str(model), device=device, kind=kind)
    if model.kind not in PREDICTION_KINDS:
        raise InputError(f"prediction kind {model.kind!r} is not one of {list(PREDICTION_KINDS)}")
    out = Path(out)
    meta = _meta(model, method=method or Path(model.model_id).name, split=split,
                 scaling=scaling or DEFAULT_SCALING[model.kind], batch_size=batch_size)  # fmt: skip
    _write_meta(out, meta)
    todo, total = _todo(datasets, out)
    log.info("%d of %d frames to predict (%d already in %s)", len(todo), total,
             total - len(todo), out)  # fmt: skip
    t0 = time.perf_counter()
    with tqdm(total=len(todo), unit="frame", disable=not progress or not todo,
              desc="predict", dynamic_ncols=True) as bar:  # fmt: skip
        for batch in _batches(todo, batch_size):
            frames = [_rgb(ds, i) for ds, i, *_ in batch]
            preds = model.predict([f[0] for f in frames], [f[1] for f in frames])
            for (_, _, scene, fid, shape), p in zip(batch, preds, strict=True):
                p = np.asarray(p, np.float32)
                if p.shape != shape:
                    raise InputError(f"{model.model_id}: prediction of {scene}/{fid} is "
                                     f"{p.shape}, the frame is {shape}")  # fmt: skip
                atomic_write_bytes(out / scene / f"{fid}.npy", _npy_bytes(p))
            bar.update(len(batch))
    dt = time.perf_counter() - t0
    return PredictSummary(str(out), split, total, len(todo), total - len(todo), round(dt, 3),
                          round(len(todo) / dt, 3) if todo and dt > 0 else 0.0, model.kind,
                          model.model_id, model.revision, model.device, model.precision)  # fmt: skip
