"""Semantic labels of the dataset: UAVid's 8 classes, their colours, and the class-index PNGs
of ``<scene>/semantic/<frame>.png`` (``docs/conventions.md``, "Semantic labels").

A published label is a single-channel uint8 PNG of the frame's size holding the class index
(position in :data:`CLASSES`), or :data:`NONE` (255) where the frame has no label (outside the
source image after undistortion). Source labels come as UAVid colour PNGs (:data:`PALETTE`).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import cv2
import numpy as np

__all__ = ["CLASSES", "PALETTE", "NONE", "GROUND", "COLUMN", "FOLDER", "info", "from_colors",
           "to_colors", "ground_mask", "encode_png", "decode_png", "read_colors", "verify_scene"]  # fmt: skip

# UAVid's classes in the dataset's order (the index of a class is its position) and their
# label colours (RGB), as UAVid publishes them.
CLASSES = ("clutter", "building", "road", "tree", "low_vegetation", "moving_car", "static_car", "human")
PALETTE = np.array([[0, 0, 0], [128, 0, 0], [128, 64, 128], [0, 128, 0], [128, 128, 0],
                    [64, 0, 128], [192, 0, 192], [64, 64, 0]], np.uint8)  # fmt: skip
NONE = 255  # no label at this pixel
GROUND = (CLASSES.index("road"), CLASSES.index("low_vegetation"))  # the paper's Table III ground
COLUMN = "semantic"  # frames.csv column: 1 = the frame has a label file, 0 = none
FOLDER = "semantic"

_KEYS = (PALETTE[:, 0].astype(np.int32) << 16) | (PALETTE[:, 1].astype(np.int32) << 8) | PALETTE[:, 2]
_ORDER = np.argsort(_KEYS)


def info(n_frames: int) -> dict:
    """The ``semantic`` entry of ``scene.json``."""
    return {"classes": list(CLASSES), "palette": PALETTE.tolist(), "none": NONE,
            "ground": [CLASSES[i] for i in GROUND], "labelled_frames": int(n_frames),
            "encoding": "uint8 PNG, class index"}  # fmt: skip


def from_colors(rgb: np.ndarray, *, name: str = "labels") -> np.ndarray:
    """(H, W, 3) uint8 UAVid colours -> (H, W) uint8 class indices; a colour outside the
    palette is an error naming it (a label image is never guessed at)."""
    from . import StoreError

    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise StoreError(f"{name}: a colour label image must be (H, W, 3) uint8, got {a.shape} {a.dtype}")
    key = (a[..., 0].astype(np.int32) << 16) | (a[..., 1].astype(np.int32) << 8) | a[..., 2]
    pos = np.clip(np.searchsorted(_KEYS[_ORDER], key), 0, len(CLASSES) - 1)
    idx = _ORDER[pos]
    bad = _KEYS[idx] != key
    if bad.any():
        y, x = np.argwhere(bad)[0]
        raise StoreError(f"{name}: {int(bad.sum())} pixel(s) have colours outside UAVid's palette "
                         f"(first: {tuple(int(v) for v in a[y, x])} at x={x}, y={y})")  # fmt: skip
    return idx.astype(np.uint8)


def to_colors(idx: np.ndarray) -> np.ndarray:
    """(H, W) class indices -> (H, W, 3) UAVid colours (NONE becomes black, like clutter)."""
    i = np.asarray(idx)
    return np.where((i < len(CLASSES))[..., None], PALETTE[np.minimum(i, len(CLASSES) - 1)], 0).astype(np.uint8)


def ground_mask(idx: np.ndarray) -> np.ndarray:
    """True where the class is a ground class (road, low vegetation)."""
    return np.isin(np.asarray(idx), GROUND)


def read_colors(path) -> np.ndarray:
    """A UAVid colour label PNG -> class indices."""
    from . import StoreError

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise StoreError(f"{path}: not a readable label image")
    return from_colors(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), name=str(path))


def encode_png(idx: np.ndarray) -> bytes:
    a = np.asarray(idx)
    if a.ndim != 2 or a.dtype != np.uint8:
        raise ValueError(f"semantic labels must be (H, W) uint8, got {a.shape} {a.dtype}")
    ok, buf = cv2.imencode(".png", a)
    if not ok:
        raise ValueError("PNG encoding of a label map failed")
    return buf.tobytes()


def decode_png(path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A published label PNG -> (H, W) uint8, checked: single channel, ``shape``, indices."""
    from . import StoreError

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise StoreError(f"{path}: not a readable label PNG")
    if img.dtype != np.uint8 or img.ndim != 2:
        raise StoreError(f"{path}: labels must be single-channel uint8, got {img.dtype} {img.shape}")
    if shape is not None and img.shape != tuple(shape):
        raise StoreError(f"{path}: labels are {img.shape}, scene image size is {tuple(shape)}")
    bad = (img >= len(CLASSES)) & (img != NONE)
    if bad.any():
        raise StoreError(f"{path}: {int(bad.sum())} pixel(s) hold no class index (0..{len(CLASSES) - 1}, {NONE})")
    return img


def verify_scene(scene_dir: Path, files: dict) -> list[str]:
    """The label files of a scene (``files``: its manifest's) against ``frames.csv``: a
    flagged frame has a readable label of the scene's size, and every label file belongs to a
    flagged frame."""
    import json

    from . import StoreError

    folder = scene_dir / FOLDER
    if not folder.is_dir() and not any(r.startswith(f"{FOLDER}/") for r in files):
        return []
    try:
        shape = tuple(json.loads((scene_dir / "scene.json").read_text())["image_size"])
    except (OSError, ValueError, KeyError) as e:
        return [f"{scene_dir / 'scene.json'}: unreadable ({e})"]
    try:
        rows = list(csv.DictReader(io.StringIO((scene_dir / "frames.csv").read_text())))
    except OSError as e:
        return [f"{scene_dir / 'frames.csv'}: unreadable ({e})"]
    flagged = {r["frame_id"] for r in rows if r.get(COLUMN) == "1"}
    problems = []
    for fid in sorted(flagged):
        try:
            decode_png(scene_dir / FOLDER / f"{fid}.png", shape)
        except StoreError as e:
            problems.append(str(e))
    for p in sorted(folder.glob("*.png")) if folder.is_dir() else []:
        if p.stem not in flagged:
            problems.append(f"{p}: label of a frame that frames.csv does not mark as labelled")
    return problems
