"""Packed HDF5 shards: one file per scene for fast reading (``uavid3d pack ROOT``).

Layout of ``<packed_dir>/<scene>.h5`` (default ``packed_dir`` = ``ROOT/packed``, outside the
scene folders so the scene manifests stay as they are)::

    attrs   format = "uavid3d-packed/2", scene_id, scene_json (scene.json text),
            frames_csv (frames.csv text), manifest_sha256 (of the scene's MANIFEST.json
            at packing time), uavid3d_version
    frame_id  (N,) str
    rgb       (N, H, W, 3) uint8, one chunk per frame
    depth     (N, H, W) uint16 (png16 scenes, metres = value / depth_scale) or float32 (npy
              scenes), one chunk per frame
    semantic  (N, H, W) uint8 class indices, one chunk per frame: only in shards of scenes
              with labels; a frame without one (frames.csv ``semantic`` 0) holds 255 and reads
              as None, as in the file layout
    rgb_sha256, depth_sha256[, semantic_sha256]  (N,) str: sha256 of each frame's stored
              array (C order bytes)

A flipped byte in a shard's data decodes silently to wrong pixels (924 m off, once), so every
frame carries the checksums of its arrays: ``UAVid3D(..., checksum=True)`` checks them on every
read and ``uavid3d pack --verify ROOT`` checks every frame; a mismatch is a ``StoreError``
naming the shard and the frame. Shards of format 1 (no checksums) are repacked.

Depth is kept in its stored encoding and decoded exactly as the file layout decodes it, so both
layouts give the same samples bit for bit. A shard is self-contained (metadata included), so the
scene folders are not needed to read it; when they are present, a shard whose manifest hash
differs from the scene's is refused as stale. Handles open lazily, once per process: a
``DataLoader`` worker (forked or spawned) opens its own (HDF5 handles must not cross a fork).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import tempfile
from pathlib import Path

__all__ = ["FORMAT", "COMPRESSIONS", "shard_path", "pack_scene", "pack_dataset", "PackedScene",
           "verify_shards"]

FORMAT = "uavid3d-packed/2"
COMPRESSIONS = ("none", "lzf", "gzip")


def shard_path(packed_dir, scene_id: str) -> Path:
    return Path(packed_dir) / f"{scene_id}.h5"


def pack_scene(scene_dir, out_path, *, compression: str = "none", check: bool = True) -> Path:
    """Pack one published scene into ``out_path`` (written atomically: temp file, then rename).

    ``check`` verifies the scene's checksums first, so a shard never freezes a corrupt file.
    ``compression``: ``none`` (fastest to read; the default), ``lzf`` or ``gzip``.
    """
    import h5py
    import numpy as np

    from .. import __version__
    from ..store import StoreError, read_scene, sha256_file, verify

    if compression not in COMPRESSIONS:
        raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
    scene_dir, out_path = Path(scene_dir), Path(out_path)
    if check:
        problems = verify(scene_dir)
        if problems:
            raise StoreError(f"{scene_dir}: not packed, checksums fail: " + "; ".join(problems[:10]))
    scene = read_scene(scene_dir)
    meta = scene.meta
    H, W = meta.image_size
    n = len(scene.frames)
    depth_dtype = np.uint16 if meta.depth_format == "png16" else np.float32
    comp = None if compression == "none" else compression
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out_path.name}.", suffix=".tmp", dir=out_path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["scene_id"] = meta.scene_id
            f.attrs["scene_json"] = (scene_dir / "scene.json").read_text()
            f.attrs["frames_csv"] = (scene_dir / "frames.csv").read_text()
            f.attrs["manifest_sha256"] = sha256_file(scene_dir / "MANIFEST.json")
            f.attrs["uavid3d_version"] = __version__
            f.create_dataset("frame_id", data=[r.frame_id for r in scene.frames],
                             dtype=h5py.string_dtype())  # fmt: skip
            rgb = f.create_dataset("rgb", (n, H, W, 3), np.uint8, chunks=(1, H, W, 3),
                                   compression=comp)  # fmt: skip
            dep = f.create_dataset("depth", (n, H, W), depth_dtype, chunks=(1, H, W),
                                   compression=comp)  # fmt: skip
            sums = {"rgb": [], "depth": []}
            for i, r in enumerate(scene.frames):
                a, d = scene.load_rgb(r.frame_id), _raw_depth(scene, r.frame_id, depth_dtype)
                rgb[i], dep[i] = a, d
                sums["rgb"].append(_sha(rgb[i]))  # of what the shard holds, read back
                sums["depth"].append(_sha(dep[i]))
            if any(r.semantic for r in scene.frames):
                sums["semantic"] = _pack_semantic(f, scene, comp)
            for k, v in sums.items():
                f.create_dataset(f"{k}_sha256", data=v, dtype=h5py.string_dtype())
        os.replace(tmp, out_path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return out_path


def _pack_semantic(f, scene, comp) -> list[str]:
    """The ``semantic`` array of a labelled scene (255 for the frames without a label) and its
    per-frame checksums."""
    import numpy as np

    from ..store import semantic

    H, W = scene.meta.image_size
    ds = f.create_dataset("semantic", (len(scene.frames), H, W), np.uint8, chunks=(1, H, W), compression=comp)
    sums = []
    for i, r in enumerate(scene.frames):
        sem = scene.load_semantic(r.frame_id)
        ds[i] = np.full((H, W), semantic.NONE, np.uint8) if sem is None else sem
        sums.append(_sha(ds[i]))
    return sums


def _sha(a) -> str:
    import hashlib

    import numpy as np

    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def _raw_depth(scene, frame_id, dtype):
    """The depth map in its stored encoding (uint16 as in the PNG, or float32)."""
    import cv2
    import numpy as np

    from ..store import StoreError

    if dtype == np.float32:
        return scene.load_depth(frame_id)
    p = scene.depth_path(frame_id)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.shape != tuple(scene.meta.image_size):
        raise StoreError(f"{p}: not a {scene.meta.image_size} uint16 depth PNG")
    return img


def pack_dataset(root, out_dir=None, *, scenes=None, compression: str = "none",
                 overwrite: bool = False, progress: bool = False) -> list[Path]:  # fmt: skip
    """Pack every scene of the dataset at ``root`` (or the named ``scenes``). A shard that is
    already up to date (same manifest hash) is kept unless ``overwrite``."""
    from ..store import StoreError

    root = Path(root)
    out_dir = Path(out_dir) if out_dir is not None else root / "packed"
    index_path = root / "dataset.json"
    if not index_path.exists():
        from .dataset import HOW_TO_GET, DatasetNotFoundError

        raise DatasetNotFoundError(f"{index_path}: missing; nothing to pack. {HOW_TO_GET}")
    all_scenes = json.loads(index_path.read_text()).get("scenes", [])
    todo = list(scenes) if scenes else all_scenes
    unknown = sorted(set(todo) - set(all_scenes))
    if unknown:
        raise StoreError(f"{index_path}: no scene(s) {unknown}; scenes: {all_scenes}")
    it = todo
    if progress:
        from tqdm import tqdm

        it = tqdm(todo, desc="pack", unit="scene")
    out = []
    for s in it:
        dst = shard_path(out_dir, s)
        if not overwrite and dst.exists() and _shard_is_current(dst, root / s):
            out.append(dst)
            continue
        out.append(pack_scene(root / s, dst, compression=compression))
    return out


def _shard_is_current(shard, scene_dir) -> bool:
    import h5py

    from ..store import sha256_file

    try:
        with h5py.File(shard, "r") as f:
            return (f.attrs.get("format") == FORMAT
                    and f.attrs.get("manifest_sha256") == sha256_file(Path(scene_dir) / "MANIFEST.json"))  # fmt: skip
    except (OSError, FileNotFoundError):
        return False


class PackedScene:
    """Read side of a shard: metadata on construction (file closed again), arrays through a
    handle opened lazily once per process."""

    layout = "packed"

    def __init__(self, path, *, scene_dir=None, checksum: bool = False):
        import h5py

        from ..store import FrameRecord, SceneMeta, StoreError, sha256_file

        self.path = Path(path)
        try:
            with h5py.File(self.path, "r") as f:
                fmt = f.attrs.get("format")
                if fmt != FORMAT:
                    raise StoreError(f"{self.path}: not a uavid3d shard of format {FORMAT!r} ({fmt!r}); "
                                     "repack with `uavid3d pack ROOT --overwrite`")  # fmt: skip
                meta = SceneMeta.from_json(json.loads(f.attrs["scene_json"]), name=f"{self.path}:scene.json")
                text = f.attrs["frames_csv"]
                digest = f.attrs["manifest_sha256"]
                ids = [s.decode() if isinstance(s, bytes) else s for s in f["frame_id"][()]]
                shapes = (f["rgb"].shape, f["depth"].shape)
                keys = ("rgb", "depth", "semantic") if "semantic" in f else ("rgb", "depth")
                self._sums = {k: [_str(x) for x in f[f"{k}_sha256"][()]] for k in keys}
                chunks = (f["rgb"].chunks, f["depth"].chunks)
                if "semantic" in f:
                    shapes, chunks = shapes + (f["semantic"].shape,), chunks + (f["semantic"].chunks,)
        except OSError as e:
            raise StoreError(f"{self.path}: unreadable shard ({e})") from e
        H, W = meta.image_size
        self.frames = []
        for i, row in enumerate(csv.DictReader(io.StringIO(text)), start=2):
            try:
                self.frames.append(FrameRecord.from_row(row, W, H))
            except (KeyError, ValueError, TypeError) as e:
                raise StoreError(f"{self.path}: frames_csv line {i}: {e}") from e
        n_sem = len(shapes) - 2  # 1 with a semantic array
        if (ids != [r.frame_id for r in self.frames]
                or shapes != ((len(ids), H, W, 3),) + ((len(ids), H, W),) * (1 + n_sem)
                or chunks != ((1, H, W, 3),) + ((1, H, W),) * (1 + n_sem)
                or (n_sem == 0 and any(r.semantic for r in self.frames))
                or any(len(v) != len(ids) for v in self._sums.values())):  # fmt: skip
            raise StoreError(f"{self.path}: frame ids, array shapes, chunks or checksums disagree with "
                             "its frames_csv")  # fmt: skip
        if scene_dir is not None and (Path(scene_dir) / "MANIFEST.json").exists():
            if sha256_file(Path(scene_dir) / "MANIFEST.json") != digest:
                raise StoreError(
                    f"{self.path}: stale shard, the scene {scene_dir} changed since packing; "
                    f"run `uavid3d pack {Path(scene_dir).parent} --overwrite`"
                )
        self.meta = meta
        self.checksum = checksum
        self._row = {fid: i for i, fid in enumerate(ids)}
        self._f = None
        self._pid = None

    def _handle(self):
        import h5py

        if self._f is None or self._pid != os.getpid():
            # A handle inherited through fork is not ours to use (nor to close).
            self._f = h5py.File(self.path, "r", rdcc_nbytes=0)
            self._pid = os.getpid()
        return self._f

    def _read(self, key: str, frame_id: str, check: bool):
        from ..store import StoreError

        i = self._row[frame_id]
        try:
            a = self._handle()[key][i]
        except OSError as e:  # a corrupt compressed chunk
            raise StoreError(f"{self.path}: frame {frame_id}: {key} unreadable ({e})") from e
        if check and _sha(a) != self._sums[key][i]:
            raise StoreError(f"{self.path}: frame {frame_id}: {key} checksum mismatch (corrupt "
                             "shard; repack with `uavid3d pack ROOT --overwrite`)")  # fmt: skip
        return a

    def rgb(self, frame_id: str):
        return self._read("rgb", frame_id, self.checksum)

    def depth(self, frame_id: str):
        import numpy as np

        raw = self._read("depth", frame_id, self.checksum)
        if raw.dtype == np.uint16:
            # Same arithmetic as store.decode_depth_png, so both layouts agree bit for bit.
            return (raw.astype(np.float32) / np.float32(self.meta.depth_scale)).astype(np.float32)
        return raw.astype(np.float32, copy=False)

    def semantic(self, frame_id: str):
        """(H, W) uint8 class indices, None for a frame without a label."""
        if not self.frames[self._row[frame_id]].semantic:
            return None
        return self._read("semantic", frame_id, self.checksum)

    def close(self) -> None:
        if self._f is not None and self._pid == os.getpid():
            self._f.close()
        self._f = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_f"], d["_pid"] = None, None
        return d

    def verify(self) -> list[str]:
        """Every frame's arrays against their checksums: the problems, one line each."""
        from ..store import StoreError

        problems = []
        for fid in self._row:
            for key in self._sums:
                try:
                    self._read(key, fid, True)
                except StoreError as e:
                    problems.append(str(e))
        return problems


def _str(x) -> str:
    return x.decode() if isinstance(x, bytes) else str(x)


def verify_shards(root, packed_dir=None) -> tuple[int, list[str]]:
    """``uavid3d pack --verify ROOT``: (shards checked, problems) over ``ROOT/packed/*.h5``."""
    from ..store import StoreError

    d = Path(packed_dir) if packed_dir is not None else Path(root) / "packed"
    shards = sorted(d.glob("*.h5"))
    if not shards:
        raise StoreError(f"{d}: no shards to verify; run `uavid3d pack {root}`")
    problems = []
    for p in shards:
        try:
            sc = PackedScene(p)
        except StoreError as e:
            problems.append(str(e))
            continue
        try:
            problems += sc.verify()
        finally:
            sc.close()
    return len(shards), problems
