"""The canonical dataset layout, shared by the synthetic world, the builder, the loader and the
benchmark (see ``docs/conventions.md`` for units and frames)::

    ROOT/dataset.json                 format version, protocol version, scene ids
    ROOT/<scene>/scene.json           CRS, global shift, vertical datum, depth range, image size,
                                      depth encoding, sources
    ROOT/<scene>/frames.csv           one row per frame (FRAME_COLUMNS)
    ROOT/<scene>/rgb/<frame>.png      8-bit RGB
    ROOT/<scene>/depth/<frame>.png    uint16, metres = value / depth_scale, 0 = invalid
                                      (or depth/<frame>.npy float32 with depth_format "npy")
    ROOT/<scene>/semantic/<frame>.png uint8 UAVid class index (:mod:`.semantic`), only for the
                                      frames whose frames.csv ``semantic`` column is 1
    ROOT/<scene>/MANIFEST.json        sha256 of every other file of the scene, written last

A scene is published when its ``MANIFEST.json`` exists: the writer puts every file in place
atomically (temp file in the same folder, then ``os.replace``) and the manifest last, so an
interrupted write never looks finished.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera, pose_from_qt, qt_from_pose
from ..errors import InputError
from . import semantic as _sem

__all__ = ["FORMAT_VERSION", "FRAME_COLUMNS", "QUALITY_COLUMNS", "StoreError", "SceneMeta", "FrameRecord",
           "SceneWriter", "Scene", "read_scene", "write_dataset_index", "read_dataset", "verify",
           "atomic_write", "atomic_write_bytes", "atomic_write_json", "sha256_file",
           "encode_depth_png", "decode_depth_png", "semantic"]  # fmt: skip

FORMAT_VERSION = "1.0"
DEFAULT_DEPTH_SCALE = 64.0
FRAME_COLUMNS = (
    "frame_id", "sequence", "index", "kind",
    "fx", "fy", "cx", "cy",
    "qw", "qx", "qy", "qz", "tx", "ty", "tz",
    "agl_m",
)  # fmt: skip
FRAME_KINDS = ("dense", "sparse")
# Optional per-frame geometry quality (written by built scenes; NaN: not measured), after
# FRAME_COLUMNS: the frame's LiDAR offset (median signed point-to-plane distance of its SfM
# points, m), the median reprojection error of the surveyed GCPs it sees (px), its camera
# centre minus the flight log, horizontally and vertically with the sequence's bias removed (m),
# and the GCP-limited 1-sigma uncertainty of its camera centre (m, docs/conventions.md).
QUALITY_COLUMNS = ("georeg_residual_m", "gcp_reproj_px", "flightlog_dxy_m", "flightlog_dz_m", "camera_sigma_m")


class StoreError(InputError):
    """A dataset file is missing, corrupt or inconsistent; the message names the file."""


# -- atomic writes -----------------------------------------------------------------------------
_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator:
    """Open a temp file beside ``path``; on success fsync it and ``os.replace`` it onto
    ``path``; on error remove it. Readers never see a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        # mkstemp makes 0600 files; published data gets the usual mode (0666 minus umask).
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    with atomic_write(path, "wb") as f:
        f.write(data)


def atomic_write_json(path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def sha256_file(path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


# -- encodings ---------------------------------------------------------------------------------
def encode_depth_png(depth: np.ndarray, scale: float = DEFAULT_DEPTH_SCALE) -> bytes:
    """float z-depth (metres, 0/NaN = invalid) -> uint16 PNG bytes, value = round(d * scale).
    Depths beyond 65535 / scale metres cannot be represented and become 0 (invalid)."""
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    q = np.where(np.isfinite(d) & (d > 0), np.rint(d * scale), 0)
    q[q > 65535] = 0
    ok, buf = cv2.imencode(".png", q.astype(np.uint16))
    if not ok:
        raise StoreError("PNG encoding of a depth map failed")
    return buf.tobytes()


def decode_depth_png(data_or_path, scale: float, *, name: str = "") -> np.ndarray:
    """uint16 PNG (bytes or path) -> float32 metres, 0 = invalid."""
    if isinstance(data_or_path, (bytes, bytearray, memoryview)):
        img = cv2.imdecode(np.frombuffer(data_or_path, np.uint8), cv2.IMREAD_UNCHANGED)
        name = name or "<bytes>"
    else:
        name = str(data_or_path)
        img = cv2.imread(name, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise StoreError(f"{name}: not a readable PNG")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise StoreError(f"{name}: depth PNG must be single-channel uint16, got {img.dtype} {img.shape}")
    return (img.astype(np.float32) / np.float32(scale)).astype(np.float32)


def encode_rgb_png(rgb: np.ndarray) -> bytes:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {a.shape} {a.dtype}")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(a, cv2.COLOR_RGB2BGR))
    if not ok:
        raise StoreError("PNG encoding of an RGB image failed")
    return buf.tobytes()


def decode_rgb(path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise StoreError(f"{path}: not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# -- records -----------------------------------------------------------------------------------
@dataclass
class SceneMeta:
    """Contents of ``scene.json``. ``global_shift`` is subtracted from projected CRS coordinates
    to get the world frame; ``vertical_datum`` names the height reference of world z (e.g.
    ``"ellipsoidal"`` or ``"EGM2008"`` or ``"DHHN2016"``)."""

    scene_id: str
    crs: str
    global_shift: tuple[float, float, float]
    vertical_datum: str
    depth_range: tuple[float, float] = (30.0, 150.0)
    image_size: tuple[int, int] = (512, 1024)  # (H, W)
    depth_format: str = "png16"  # "png16" or "npy"
    depth_scale: float = DEFAULT_DEPTH_SCALE
    sources: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    semantic: dict | None = None  # classes and palette of the label files (scenes with labels)

    def to_json(self) -> dict:
        d = asdict(self)
        if d["semantic"] is None:  # scenes without labels keep their scene.json as it was
            del d["semantic"]
        d["global_shift"] = [float(v) for v in self.global_shift]
        d["depth_range"] = [float(v) for v in self.depth_range]
        d["image_size"] = [int(v) for v in self.image_size]
        d["format_version"] = FORMAT_VERSION
        return d

    @classmethod
    def from_json(cls, d: dict, *, name: str = "scene.json") -> SceneMeta:
        required = ("scene_id", "crs", "global_shift", "vertical_datum")
        missing = [k for k in required if k not in d]
        if missing:
            raise StoreError(f"{name}: missing keys {missing}")
        d = dict(d)
        d.pop("format_version", None)
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise StoreError(f"{name}: unknown keys {sorted(unknown)}")
        d["global_shift"] = tuple(float(v) for v in d["global_shift"])
        d["depth_range"] = tuple(float(v) for v in d.get("depth_range", (30.0, 150.0)))
        d["image_size"] = tuple(int(v) for v in d.get("image_size", (512, 1024)))
        if d.get("depth_format", "png16") not in ("png16", "npy"):
            raise StoreError(f"{name}: depth_format must be png16 or npy")
        return cls(**d)


@dataclass
class FrameRecord:
    """One row of ``frames.csv``. ``semantic``: the frame has a label file (the ``semantic``
    column, written only by scenes where some frame has one)."""

    frame_id: str
    sequence: str
    index: int
    kind: str
    camera: Camera
    cam_from_world: np.ndarray
    agl_m: float = float("nan")
    semantic: bool = False
    quality: dict = field(default_factory=dict)  # QUALITY_COLUMNS -> float (missing: NaN)

    @staticmethod
    def make_id(sequence: str, index: int) -> str:
        return f"{sequence}_{int(index):06d}"

    def row(self, semantic_column: bool = False, quality_columns: bool = False) -> list[str]:
        if self.kind not in FRAME_KINDS:
            raise ValueError(f"frame kind must be one of {FRAME_KINDS}, got {self.kind!r}")
        q, t = qt_from_pose(self.cam_from_world)
        vals = [*self.camera.params(), *q, *t, self.agl_m]
        if quality_columns:
            vals += [float("nan") if self.quality.get(k) is None else self.quality[k] for k in QUALITY_COLUMNS]
        return [self.frame_id, self.sequence, str(int(self.index)), self.kind] + [
            repr(float(v)) for v in vals
        ] + (["1" if self.semantic else "0"] if semantic_column else [])

    @classmethod
    def from_row(cls, row: dict, width: int, height: int) -> FrameRecord:
        f = {k: float(row[k]) for k in FRAME_COLUMNS[4:]}
        cam = Camera.from_params(f["fx"], f["fy"], f["cx"], f["cy"], width, height)
        T = pose_from_qt([f["qw"], f["qx"], f["qy"], f["qz"]], [f["tx"], f["ty"], f["tz"]])
        quality = {k: float(row[k]) for k in QUALITY_COLUMNS if row.get(k) not in (None, "")}
        return cls(row["frame_id"], row["sequence"], int(row["index"]), row["kind"], cam, T,
                   f["agl_m"], row.get(_sem.COLUMN) == "1", quality)  # fmt: skip


# -- writing -----------------------------------------------------------------------------------
class SceneWriter:
    """Write one scene: frames and extra files go in atomically as they come; ``close()``
    writes ``frames.csv``, ``scene.json`` and last ``MANIFEST.json``.

    Use as a context manager; on an exception the manifest is not written (and any earlier
    manifest of the folder is removed on entry), so the scene is not published.
    """

    def __init__(self, root: str | os.PathLike, meta: SceneMeta):
        self.meta = meta
        self.dir = Path(root) / meta.scene_id
        self.dir.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(FileNotFoundError):
            (self.dir / "MANIFEST.json").unlink()
        self.records: list[FrameRecord] = []

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_):
        if exc_type is None:
            self.close()

    def depth_relpath(self, frame_id: str) -> str:
        ext = "npy" if self.meta.depth_format == "npy" else "png"
        return f"depth/{frame_id}.{ext}"

    def add_frame(self, record: FrameRecord, rgb: np.ndarray | None, depth: np.ndarray | None,
                  semantic: np.ndarray | None = None):  # fmt: skip
        """Write a frame's RGB, depth and class-index labels (each may be None: not written
        here; a record whose ``semantic`` is set has its label file written by the caller)."""
        H, W = self.meta.image_size
        if (record.camera.height, record.camera.width) != (H, W):
            raise ValueError(
                f"frame {record.frame_id}: camera is {record.camera.height}x{record.camera.width},"
                f" scene image size is {H}x{W}"
            )
        if rgb is not None:
            if rgb.shape[:2] != (H, W):
                raise ValueError(f"frame {record.frame_id}: rgb is {rgb.shape[:2]}, not {(H, W)}")
            atomic_write_bytes(self.dir / f"rgb/{record.frame_id}.png", encode_rgb_png(rgb))
        if depth is not None:
            if depth.shape != (H, W):
                raise ValueError(f"frame {record.frame_id}: depth is {depth.shape}, not {(H, W)}")
            path = self.dir / self.depth_relpath(record.frame_id)
            if self.meta.depth_format == "npy":
                buf = io.BytesIO()
                np.save(buf, np.where(np.isfinite(depth), depth, 0).astype(np.float32))
                atomic_write_bytes(path, buf.getvalue())
            else:
                atomic_write_bytes(path, encode_depth_png(depth, self.meta.depth_scale))
        if semantic is not None:
            if semantic.shape != (H, W):
                raise ValueError(f"frame {record.frame_id}: labels are {semantic.shape}, not {(H, W)}")
            atomic_write_bytes(self.dir / f"{_sem.FOLDER}/{record.frame_id}.png", _sem.encode_png(semantic))
            record.semantic = True
        self.records.append(record)

    def add_file(self, relpath: str, data: bytes) -> Path:
        """An extra file of the scene (QA report, COLMAP model, ...), covered by the manifest."""
        path = self.dir / relpath
        atomic_write_bytes(path, data)
        return path

    def close(self) -> Path:
        self.records.sort(key=lambda r: (r.sequence, r.index))
        ids = [r.frame_id for r in self.records]
        if len(set(ids)) != len(ids):
            raise ValueError(f"scene {self.meta.scene_id}: duplicate frame ids")
        n_sem = sum(r.semantic for r in self.records)
        if n_sem:
            self.meta.semantic = _sem.info(n_sem)
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        has_q = any(r.quality for r in self.records)
        w.writerow(FRAME_COLUMNS + (QUALITY_COLUMNS if has_q else ()) + ((_sem.COLUMN,) if n_sem else ()))
        for r in self.records:
            w.writerow(r.row(semantic_column=bool(n_sem), quality_columns=has_q))
        atomic_write_bytes(self.dir / "frames.csv", buf.getvalue().encode())
        atomic_write_json(self.dir / "scene.json", self.meta.to_json())
        return write_manifest(self.dir)


def write_manifest(scene_dir: str | os.PathLike) -> Path:
    """sha256 of every file under ``scene_dir`` (except the manifest and temp files)."""
    scene_dir = Path(scene_dir)
    files = {}
    for p in sorted(scene_dir.rglob("*")):
        rel = p.relative_to(scene_dir).as_posix()
        if p.is_file() and rel != "MANIFEST.json" and not p.name.startswith("."):
            files[rel] = sha256_file(p)
    path = scene_dir / "MANIFEST.json"
    atomic_write_json(path, {"format_version": FORMAT_VERSION, "algorithm": "sha256",
                             "files": files})  # fmt: skip
    return path


def write_dataset_index(root, scene_ids, *, name: str = "uavid3d", protocol_version: str,
                        extra: dict | None = None) -> Path:  # fmt: skip
    """``dataset.json``: format version, protocol version and the scenes of the dataset."""
    path = Path(root) / "dataset.json"
    atomic_write_json(path, {"format_version": FORMAT_VERSION, "name": name,
                             "protocol_version": protocol_version,
                             "scenes": sorted(scene_ids), **(extra or {})})  # fmt: skip
    return path


# -- reading -----------------------------------------------------------------------------------
class Scene:
    """A published scene: metadata, frame records, and lazy access to images and depth."""

    def __init__(self, scene_dir: Path, meta: SceneMeta, frames: list[FrameRecord]):
        self.dir = scene_dir
        self.meta = meta
        self.frames = frames
        self._by_id = {f.frame_id: f for f in frames}

    @property
    def scene_id(self) -> str:
        return self.meta.scene_id

    def __len__(self):
        return len(self.frames)

    def frame(self, frame_id: str) -> FrameRecord:
        try:
            return self._by_id[frame_id]
        except KeyError:
            raise StoreError(f"{self.dir / 'frames.csv'}: no frame {frame_id!r}") from None

    def rgb_path(self, frame_id: str) -> Path:
        return self.dir / f"rgb/{frame_id}.png"

    def depth_path(self, frame_id: str) -> Path:
        ext = "npy" if self.meta.depth_format == "npy" else "png"
        return self.dir / f"depth/{frame_id}.{ext}"

    def load_rgb(self, frame_id: str) -> np.ndarray:
        p = self.rgb_path(frame_id)
        if not p.exists():
            raise StoreError(f"{p}: missing RGB image")
        return decode_rgb(p)

    def load_depth(self, frame_id: str) -> np.ndarray:
        p = self.depth_path(frame_id)
        if not p.exists():
            raise StoreError(f"{p}: missing depth map")
        if self.meta.depth_format == "npy":
            try:
                d = np.load(p, allow_pickle=False)
            except Exception as e:
                raise StoreError(f"{p}: unreadable depth array ({e})") from e
        else:
            d = decode_depth_png(p, self.meta.depth_scale)
        if d.shape != tuple(self.meta.image_size):
            raise StoreError(f"{p}: depth is {d.shape}, scene image size is {self.meta.image_size}")
        return d.astype(np.float32, copy=False)

    def semantic_path(self, frame_id: str) -> Path:
        return self.dir / f"{_sem.FOLDER}/{frame_id}.png"

    def load_semantic(self, frame_id: str) -> np.ndarray | None:
        """(H, W) uint8 class indices (:mod:`uavid3d.store.semantic`), None for a frame without
        a label."""
        if not self.frame(frame_id).semantic:
            return None
        p = self.semantic_path(frame_id)
        if not p.exists():
            raise StoreError(f"{p}: missing label file (frames.csv marks the frame as labelled)")
        return _sem.decode_png(p, self.meta.image_size)


def read_scene(scene_dir: str | os.PathLike, *, check: bool = False) -> Scene:
    """Open a published scene. ``check=True`` also verifies every checksum."""
    scene_dir = Path(scene_dir)
    mpath = scene_dir / "MANIFEST.json"
    if not mpath.exists():
        raise StoreError(f"{mpath}: missing; the scene is not published (incomplete write?)")
    jpath = scene_dir / "scene.json"
    try:
        meta = SceneMeta.from_json(json.loads(jpath.read_text()), name=str(jpath))
    except FileNotFoundError:
        raise StoreError(f"{jpath}: missing") from None
    except json.JSONDecodeError as e:
        raise StoreError(f"{jpath}: not valid JSON ({e})") from e
    cpath = scene_dir / "frames.csv"
    try:
        text = cpath.read_text()
    except FileNotFoundError:
        raise StoreError(f"{cpath}: missing") from None
    rows = list(csv.DictReader(io.StringIO(text)))
    if not text.startswith(",".join(FRAME_COLUMNS)):
        raise StoreError(f"{cpath}: header must be {','.join(FRAME_COLUMNS)}")
    H, W = meta.image_size
    frames = []
    for i, row in enumerate(rows, start=2):
        try:
            frames.append(FrameRecord.from_row(row, W, H))
        except (KeyError, ValueError, TypeError) as e:
            raise StoreError(f"{cpath}: line {i}: {e}") from e
    if check:
        problems = verify(scene_dir)
        if problems:
            raise StoreError("; ".join(problems))
    return Scene(scene_dir, meta, frames)


def read_dataset(root: str | os.PathLike) -> tuple[dict, list[Scene]]:
    """``dataset.json`` and its scenes."""
    root = Path(root)
    path = root / "dataset.json"
    if not path.exists():
        raise StoreError(f"{path}: missing; is {root} a uavid3d dataset?")
    try:
        index = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise StoreError(f"{path}: not valid JSON ({e})") from e
    except OSError as e:
        raise StoreError(f"{path}: cannot read ({e.strerror})") from None
    scenes = index.get("scenes", []) if isinstance(index, dict) else None
    if not isinstance(scenes, list) or not all(isinstance(s, str) for s in scenes):
        raise StoreError(f"{path}: must be a JSON object whose 'scenes' is a list of scene folder "
                         f"names, got {type(index).__name__ if scenes is None else scenes!r}")  # fmt: skip
    return index, [read_scene(root / s) for s in scenes]


def verify(path: str | os.PathLike) -> list[str]:
    """Check the manifest(s) under ``path`` (a scene folder or a dataset root). Returns a list
    of problems, each naming a file; empty when everything matches."""
    path = Path(path)
    if (path / "dataset.json").exists():
        index = json.loads((path / "dataset.json").read_text())
        return [p for s in index.get("scenes", []) for p in verify(path / s)]
    mpath = path / "MANIFEST.json"
    if not mpath.exists():
        return [f"{mpath}: missing"]
    try:
        files = json.loads(mpath.read_text())["files"]
    except (json.JSONDecodeError, KeyError) as e:
        return [f"{mpath}: unreadable ({e})"]
    problems = []
    for rel, digest in files.items():
        p = path / rel
        if not p.is_file():
            problems.append(f"{p}: missing")
        elif sha256_file(p) != digest:
            problems.append(f"{p}: checksum mismatch")
    for p in path.rglob("*"):
        rel = p.relative_to(path).as_posix()
        if p.is_file() and rel != "MANIFEST.json" and rel not in files and not p.name.startswith("."):
            problems.append(f"{p}: not in the manifest")
    return problems + _sem.verify_scene(path, files)
