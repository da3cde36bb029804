"""The dataset class, in the manner of torchgeo: a contract of ``root, split, transforms`` whose
samples are dicts of numpy arrays. No torch import here; see :mod:`uavid3d.data.torch`.

A sample (before transforms) holds, for the requested ``modalities``:

================  ===========================  ===============================================
key               shape, dtype                 meaning
================  ===========================  ===============================================
``image``         (3, H, W) float32            RGB in [0, 1]
``depth``         (1, H, W) float32            z-depth in metres, 0 = invalid
``valid``         (1, H, W) bool               ``depth > 0`` (finite)
``K``             (3, 3) float64               pinhole intrinsics, pixel centres at +0.5
``cam_from_world``(4, 4) float64               pose (COLMAP convention), shifted world frame
``agl``           () float64                   camera height above ground, metres (NaN if
                                               unknown)
``depth_range``   (2,) float64                 the scene's evaluation range [min, max] metres
``semantic``      (1, H, W) uint8 or None      UAVid class index per pixel
                                               (``uavid3d.store.semantic.CLASSES``; 255 = no
                                               label); None for a frame without a label file
                                               (frames.csv ``semantic`` 0): never made up
``scene``         str                          scene id (always present)
``frame``         str                          frame id ``<sequence>_<index:06d>`` (always)
``kind``          str                          ``dense`` or ``sparse`` (always)
================  ===========================  ===============================================

``semantic`` is not loaded by default. A frame without a label gives None, which PyTorch's
default collate refuses: select labelled frames (``UAVid3D.record(i).semantic``) or collate
with your own function.

K and the pose stay float64: world coordinates are only "near" the origin after the global shift,
and float32 would cost centimetres there (``docs/conventions.md``).

Two on-disk layouts are read, with the same result bit for bit: the canonical file layout of
:mod:`uavid3d.store` and the packed HDF5 shards of :mod:`uavid3d.data.packed`.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..store import FrameRecord, SceneMeta, StoreError, verify

__all__ = ["UAVid3D", "DatasetNotFoundError", "MODALITIES", "DEFAULT_MODALITIES", "KINDS",
           "FileScene", "image_to_float"]  # fmt: skip

MODALITIES = ("image", "depth", "valid", "K", "cam_from_world", "agl", "depth_range", "semantic")
DEFAULT_MODALITIES = ("image", "depth", "valid", "K", "cam_from_world", "agl")
KINDS = ("dense", "sparse", "all")
LAYOUTS = ("auto", "files", "packed")

HOW_TO_GET = (
    "To get a dataset: build UAVid-3D-Scenes from your UAVid copy with `uavid3d build RECIPE` "
    "(one recipe per scene, `uavid3d recipes propose` drafts them; see README), or make the "
    "synthetic UAVid-like scenes with `uavid3d demo` and point root at the dataset folder it "
    "writes (the one holding dataset.json); then optionally `uavid3d pack ROOT` for the fast "
    "packed layout."
)


class DatasetNotFoundError(InputError):
    """The dataset root is missing or holds no uavid3d dataset; the message says how to get it."""


def image_to_float(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1] (one pass, no float64 temporary)."""
    return np.multiply(rgb.transpose(2, 0, 1), np.float32(1.0 / 255.0), dtype=np.float32)


class FileScene:
    """A scene read from the canonical file layout (``uavid3d.store``)."""

    layout = "files"

    def __init__(self, scene):
        self.scene = scene
        self.meta: SceneMeta = scene.meta
        self.frames: list[FrameRecord] = scene.frames

    def rgb(self, frame_id: str) -> np.ndarray:
        return self.scene.load_rgb(frame_id)

    def depth(self, frame_id: str) -> np.ndarray:
        return self.scene.load_depth(frame_id)

    def semantic(self, frame_id: str) -> np.ndarray | None:
        return self.scene.load_semantic(frame_id)

    def close(self) -> None:
        pass


class UAVid3D:
    """UAVid-3D-Scenes (or any dataset in the uavid3d layout, e.g. the synthetic presets).

    Args:
        root: dataset root (holds ``dataset.json``).
        split: ``"train"``, ``"val"``, ``"test"`` (a frame list ``<split>_files.txt``, see
            :mod:`uavid3d.data.splits`), ``"all"`` (every frame), or a path to a frame list.
        kind: ``"dense"`` (dense MVS depth), ``"sparse"`` (SfM point depth) or ``"all"``.
        modalities: keys to load, a subset of :data:`MODALITIES`; ``scene``, ``frame`` and
            ``kind`` are always present.
        transforms: ``callable(sample) -> sample`` applied last (e.g.
            :class:`uavid3d.data.transforms.Resize`; those keep ``K`` right).
        splits: folder of split frame lists; default ``ROOT/splits`` if it exists, else the
            repository's ``splits/<dataset name>``.
        layout: ``"files"``, ``"packed"`` (HDF5 shards from ``uavid3d pack``) or ``"auto"``
            (a scene's shard where it exists, else its files).
        packed_dir: folder of the shards, default ``ROOT/packed``.
        checksum: verify every scene's manifest on construction (slow on big data), and each
            packed frame's arrays against the shard's per-frame checksums on every read.

    Raises:
        DatasetNotFoundError: ``root`` holds no dataset (the message says how to get one).
        InputError: a bad argument, split file or frame list.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        kind: str = "dense",
        modalities: Sequence[str] = DEFAULT_MODALITIES,
        transforms: Callable[[dict], dict] | None = None,
        *,
        splits: str | os.PathLike | None = None,
        layout: str = "auto",
        packed_dir: str | os.PathLike | None = None,
        checksum: bool = False,
    ):
        self.root = Path(root)
        if kind not in KINDS:
            raise InputError(f"kind must be one of {KINDS}, got {kind!r}")
        if layout not in LAYOUTS:
            raise InputError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        if isinstance(modalities, str):
            modalities = (modalities,)
        bad = [m for m in modalities if m not in MODALITIES]
        if bad:
            raise InputError(f"unknown modalities {bad}; known: {list(MODALITIES)}")
        self.split, self.kind, self.layout = split, kind, layout
        self.splits_dir = Path(splits) if splits is not None else None
        self.modalities = tuple(modalities)
        self.transforms = transforms
        self.packed_dir = Path(packed_dir) if packed_dir is not None else self.root / "packed"

        self.checksum = checksum
        self.index = self._read_index()
        if checksum:
            problems = verify(self.root)
            if problems:
                raise StoreError(f"{self.root}: checksum verification failed: " + "; ".join(problems[:10]))
        self._scenes = {s: self._open_scene(s) for s in self.index.get("scenes", [])}
        for s, src in self._scenes.items():
            _warn_accepted_qa(s, src.meta)
        self._items = self._select()

    # -- construction ------------------------------------------------------------------------
    def _read_index(self) -> dict:
        if not self.root.is_dir():
            raise DatasetNotFoundError(f"{self.root}: dataset root does not exist. {HOW_TO_GET}")
        if not (self.root / "dataset.json").exists():
            raise DatasetNotFoundError(
                f"{self.root}: no dataset.json, so this is not a uavid3d dataset root. {HOW_TO_GET}"
            )
        import json

        try:
            return json.loads((self.root / "dataset.json").read_text())
        except json.JSONDecodeError as e:
            raise StoreError(f"{self.root / 'dataset.json'}: not valid JSON ({e})") from e

    def _open_scene(self, scene_id: str):
        from .packed import PackedScene, shard_path

        shard = shard_path(self.packed_dir, scene_id)
        if self.layout == "packed" or (self.layout == "auto" and shard.exists()):
            if not shard.exists():
                raise StoreError(
                    f"{shard}: missing packed shard of scene {scene_id!r}; run "
                    f"`uavid3d pack {self.root}` (or use layout='files')"
                )
            return PackedScene(shard, scene_dir=self.root / scene_id, checksum=self.checksum)
        if not (self.root / scene_id).is_dir():
            raise StoreError(
                f"{self.root / scene_id}: scene folder missing (and no shard {shard}). {HOW_TO_GET}"
            )
        from ..store import read_scene

        return FileScene(read_scene(self.root / scene_id))

    def _select(self) -> list[tuple[str, FrameRecord]]:
        def kind_ok(rec):
            return self.kind == "all" or rec.kind == self.kind

        if self.split == "all":
            return [(s, r) for s, src in self._scenes.items() for r in src.frames if kind_ok(r)]
        from .splits import read_split, resolve_split_file

        path = resolve_split_file(self.root, self.index, self.split, self.splits_dir)
        entries = read_split(path)
        by_id = {s: {r.frame_id: r for r in src.frames} for s, src in self._scenes.items()}
        items, unknown = [], []
        for scene, fid in entries:
            rec = by_id.get(scene, {}).get(fid)
            if rec is None:
                unknown.append(f"{scene} {fid}")
            elif kind_ok(rec):
                items.append((scene, rec))
        if unknown:
            raise InputError(
                f"{path}: {len(unknown)} listed frame(s) are not in the dataset at {self.root} "
                f"(first: {', '.join(unknown[:5])}); run `uavid3d splits check {path.parent} "
                f"--data {self.root}`"
            )
        return items

    # -- access ------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._items)

    @property
    def frames(self) -> list[tuple[str, str]]:
        """``(scene, frame_id)`` of every sample, in sample order."""
        return [(s, r.frame_id) for s, r in self._items]

    def scene_meta(self, scene_id: str) -> SceneMeta:
        return self._scenes[scene_id].meta

    def record(self, idx: int) -> FrameRecord:
        return self._items[idx][1]

    def layout_of(self, scene_id: str) -> str:
        return self._scenes[scene_id].layout

    def __getitem__(self, idx: int) -> dict:
        if not -len(self) <= idx < len(self):
            raise IndexError(f"index {idx} out of range for {len(self)} samples")
        scene_id, rec = self._items[idx]
        src = self._scenes[scene_id]
        mods = self.modalities
        sample: dict = {"scene": scene_id, "frame": rec.frame_id, "kind": rec.kind}
        if "image" in mods:
            sample["image"] = image_to_float(src.rgb(rec.frame_id))
        if "depth" in mods or "valid" in mods:
            d = src.depth(rec.frame_id)
            if "depth" in mods:
                sample["depth"] = d[None]
            if "valid" in mods:
                sample["valid"] = (np.isfinite(d) & (d > 0))[None]
        if "K" in mods:
            sample["K"] = np.array(rec.camera.K, dtype=np.float64)
        if "cam_from_world" in mods:
            sample["cam_from_world"] = np.array(rec.cam_from_world, dtype=np.float64)
        if "agl" in mods:
            sample["agl"] = np.array(rec.agl_m, dtype=np.float64)
        if "depth_range" in mods:
            sample["depth_range"] = np.array(src.meta.depth_range, dtype=np.float64)
        if "semantic" in mods:
            sem = src.semantic(rec.frame_id)
            sample["semantic"] = None if sem is None else sem[None]
        if self.transforms is not None:
            sample = self.transforms(sample)
        return sample

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def plot(self, sample: dict, prediction=None, **kw):
        """See :func:`uavid3d.data.plot.plot`."""
        from .plot import plot

        return plot(sample, prediction, **kw)

    def close(self) -> None:
        """Close open shard handles (they reopen lazily on the next access)."""
        for src in self._scenes.values():
            src.close()

    def __repr__(self) -> str:
        layouts = sorted({s.layout for s in self._scenes.values()})
        return (f"UAVid3D(root={str(self.root)!r}, split={self.split!r}, kind={self.kind!r}, "
                f"samples={len(self)}, layout={'+'.join(layouts) or '-'})")  # fmt: skip


class GeometryQaWarning(UserWarning):
    """A scene was published with ``uavid3d build --accept-qa``: its cameras failed the
    geometry gate (scene.json ``geometry_qa``)."""


def _warn_accepted_qa(scene_id: str, meta: SceneMeta) -> None:
    qa = meta.extra.get("geometry_qa") or {}
    if qa and not qa.get("passed", True):
        lines = "; ".join(f"{k}: {', '.join(v)}" for k, v in sorted((qa.get("failures") or {}).items()))
        warnings.warn(f"scene {scene_id} was published with --accept-qa although its geometry failed the gate "
                      f"({lines}); its poses may be wrong", GeometryQaWarning, stacklevel=3)  # fmt: skip
