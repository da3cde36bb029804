"""A tiny fake dataset in the canonical layout, written with :class:`uavid3d.store.SceneWriter`:
for the loader's tests and benchmark, and for checking a training loop without the real data.

Geometry is consistent (a camera above a ground plane with boxes on it, depth = z-depth of the
ray hits), so K, poses and depth agree; images are smooth colour fields with noise so PNG
decoding costs what it costs on real frames. Seeded: the same arguments give the same bytes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import PROTOCOL_VERSION
from ..camera import Camera, look_at
from ..store import FrameRecord, SceneMeta, SceneWriter, write_dataset_index

__all__ = ["make_fake_dataset"]


def _frame(cam: Camera, T: np.ndarray, rng, boxes) -> tuple[np.ndarray, np.ndarray]:
    """Depth of ground plane z=0 plus axis-aligned boxes, and an RGB image shaded from it."""
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t
    rays = cam.rays() @ R  # world directions of camera rays with z_cam = 1
    with np.errstate(divide="ignore", invalid="ignore"):
        s_ground = np.where(rays[..., 2] < 0, -C[2] / rays[..., 2], np.inf)
    s = s_ground.copy()
    for (x0, y0, x1, y1, h) in boxes:
        with np.errstate(divide="ignore", invalid="ignore"):
            s_top = (h - C[2]) / rays[..., 2]
        p = C + rays * s_top[..., None]
        hit = (s_top > 0) & (p[..., 0] >= x0) & (p[..., 0] <= x1) & (p[..., 1] >= y0) & (p[..., 1] <= y1)
        s = np.where(hit & (s_top < s), s_top, s)
    depth = np.where(np.isfinite(s), s, 0).astype(np.float32)  # z-depth = s since z_cam = 1
    H, W = depth.shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    base = np.stack([np.sin(xx / 37.0), np.cos(yy / 23.0), np.sin((xx + yy) / 51.0)], -1)
    shade = np.clip(depth / 200.0, 0, 1)[..., None]
    rgb = 110 + 60 * base - 40 * shade + rng.normal(0, 6, (H, W, 3))
    return np.clip(rgb, 0, 255).astype(np.uint8), depth


def _labels(size, seed: int, n: int, unlabelled_every: int) -> np.ndarray | None:
    """8x8 blocks of random classes (their own generator: the other arrays stay as they were)."""
    if not unlabelled_every or n % unlabelled_every == unlabelled_every - 1:
        return None
    H, W = size
    blocks = np.random.default_rng(seed).integers(0, 8, (H // 8 + 1, W // 8 + 1)).astype(np.uint8)
    return np.ascontiguousarray(blocks.repeat(8, 0).repeat(8, 1)[:H, :W])


def make_fake_dataset(root, *, scenes=("alpha", "beta"), sequences_per_scene: int = 1,
                      frames_per_sequence: int = 3, size=(64, 128), depth_format: str = "png16",
                      sparse_every: int = 3, seed: int = 0, unlabelled_every: int = 0) -> Path:  # fmt: skip
    """Write a fake dataset at ``root``; returns ``root``.

    Scene ``k`` has sequences ``<scene>seq<j>`` (globally unique, as UAVid's are) with frames
    ``<sequence>_<index:06d>``; every ``sparse_every``-th frame is of kind ``sparse`` (about 2 %
    of its pixels keep depth, like SfM points). ``unlabelled_every`` > 0: every frame gets
    blocky class-index labels except each ``unlabelled_every``-th (0: no labels at all).
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    H, W = size
    cam = Camera.from_fov(70.0, W, H)
    for scene in scenes:
        meta = SceneMeta(scene_id=scene, crs="EPSG:32632", global_shift=(500000.0, 5650000.0, 0.0),
                         vertical_datum="ellipsoidal", depth_range=(30.0, 150.0), image_size=(H, W),
                         depth_format=depth_format, sources={"fake": True})  # fmt: skip
        boxes = [tuple(rng.uniform(-30, 30, 2)) for _ in range(4)]
        boxes = [(x, y + 60, x + 12, y + 72, float(rng.uniform(6, 20))) for x, y in boxes]
        with SceneWriter(root, meta) as w:
            n = 0
            for j in range(sequences_per_scene):
                seq = f"{scene}seq{j}"
                for i in range(frames_per_sequence):
                    agl = 45.0 + 2 * j + float(rng.uniform(-1, 1))
                    T = look_at([3.0 * i, 10.0 * j, agl], [3.0 * i, 10.0 * j + 60.0, 0.0])
                    rgb, depth = _frame(cam, T, rng, boxes)
                    kind = "sparse" if sparse_every and n % sparse_every == sparse_every - 1 else "dense"
                    if kind == "sparse":
                        depth = np.where(rng.random(depth.shape) < 0.02, depth, 0).astype(np.float32)
                    rec = FrameRecord(FrameRecord.make_id(seq, 10 * i), seq, 10 * i, kind, cam, T, agl)
                    w.add_frame(rec, rgb, depth, _labels(size, seed + n, n, unlabelled_every))
                    n += 1
    write_dataset_index(root, scenes, name="fake", protocol_version=PROTOCOL_VERSION)
    return root
