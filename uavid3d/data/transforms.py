"""Sample transforms that keep the intrinsics right (``docs/conventions.md``: pixel centres at
+0.5, so a resize scales ``cx, cy`` with the image and a crop shifts them).

* ``image`` is resampled with area averaging when shrinking and bilinear when enlarging.
* ``depth``, ``valid`` and ``semantic`` use exact nearest neighbour (pixel-centre aligned,
  ``cv2.INTER_NEAREST_EXACT``): interpolating depth would invent surfaces between a roof and
  the street below it, sparse depth must stay sparse, and a class index has no in-between. A
  ``semantic`` of None (a frame without a label) stays None.
* ``K`` follows :meth:`uavid3d.camera.Camera.resize` / :meth:`~uavid3d.camera.Camera.crop`.

Each transform is ``callable(sample) -> sample`` (a new dict; arrays are not modified in place).
"""

from __future__ import annotations

import numpy as np

from ..camera import Camera

__all__ = ["Compose", "Resize", "Crop", "CenterCrop", "RandomCrop", "spatial_size"]

_SPATIAL = ("image", "depth", "valid", "semantic")


def spatial_size(sample: dict) -> tuple[int, int]:
    """(H, W) of the sample's image/depth arrays (all must agree)."""
    sizes = {tuple(sample[k].shape[-2:]) for k in _SPATIAL if sample.get(k) is not None}
    if not sizes:
        raise ValueError("sample has no image, depth or valid array: its size is unknown")
    if len(sizes) > 1:
        raise ValueError(f"sample arrays disagree in size: {sorted(sizes)}")
    return sizes.pop()


class Compose:
    def __init__(self, transforms):
        self.transforms = list(transforms)

    def __call__(self, sample: dict) -> dict:
        for t in self.transforms:
            sample = t(sample)
        return sample

    def reseed(self, seed: int) -> None:
        for i, t in enumerate(self.transforms):
            if hasattr(t, "reseed"):
                t.reseed(seed + i)

    def __repr__(self):
        return f"Compose({self.transforms!r})"


class Resize:
    """Resample to ``height x width``."""

    def __init__(self, height: int, width: int):
        if height <= 0 or width <= 0:
            raise ValueError(f"size must be positive, got {height}x{width}")
        self.height, self.width = int(height), int(width)

    def __call__(self, sample: dict) -> dict:
        import cv2

        H, W = spatial_size(sample)
        h, w = self.height, self.width
        out = dict(sample)
        if "image" in sample:
            interp = cv2.INTER_AREA if (h < H and w < W) else cv2.INTER_LINEAR
            img = np.ascontiguousarray(sample["image"].transpose(1, 2, 0))
            r = cv2.resize(img, (w, h), interpolation=interp)
            out["image"] = np.ascontiguousarray(r.reshape(h, w, -1).transpose(2, 0, 1))
        if "depth" in sample:
            d = cv2.resize(sample["depth"][0], (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
            out["depth"] = d[None]
        if "valid" in sample:
            v = sample["valid"][0].astype(np.uint8)
            out["valid"] = cv2.resize(v, (w, h), interpolation=cv2.INTER_NEAREST_EXACT).astype(bool)[None]
        if sample.get("semantic") is not None:
            out["semantic"] = cv2.resize(sample["semantic"][0], (w, h), interpolation=cv2.INTER_NEAREST_EXACT)[None]
        if "K" in sample:
            out["K"] = Camera(sample["K"], W, H).resize(w, h).K.copy()
        return out

    def __repr__(self):
        return f"Resize({self.height}, {self.width})"


class Crop:
    """The sub-image of ``height x width`` whose top-left pixel is ``(x0, y0)``."""

    def __init__(self, x0: int, y0: int, height: int, width: int):
        self.x0, self.y0, self.height, self.width = int(x0), int(y0), int(height), int(width)

    def __call__(self, sample: dict) -> dict:
        H, W = spatial_size(sample)
        return _crop(sample, self.x0, self.y0, self.height, self.width, H, W)

    def __repr__(self):
        return f"Crop(x0={self.x0}, y0={self.y0}, height={self.height}, width={self.width})"


def _crop(sample, x0, y0, h, w, H, W):
    if x0 < 0 or y0 < 0 or x0 + w > W or y0 + h > H:
        raise ValueError(f"crop ({x0}, {y0}, {h}x{w}) leaves the {H}x{W} image")
    out = dict(sample)
    for k in _SPATIAL:
        if sample.get(k) is not None:
            out[k] = np.ascontiguousarray(sample[k][:, y0 : y0 + h, x0 : x0 + w])
    if "K" in sample:
        out["K"] = Camera(sample["K"], W, H).crop(x0, y0, w, h).K.copy()
    return out


class CenterCrop:
    def __init__(self, height: int, width: int):
        self.height, self.width = int(height), int(width)

    def __call__(self, sample: dict) -> dict:
        H, W = spatial_size(sample)
        return _crop(sample, (W - self.width) // 2, (H - self.height) // 2, self.height,
                     self.width, H, W)  # fmt: skip

    def __repr__(self):
        return f"CenterCrop({self.height}, {self.width})"


class RandomCrop:
    """A uniformly placed ``height x width`` crop. ``seed`` makes it repeatable; the torch
    adapter reseeds it per DataLoader worker so workers do not draw the same crops."""

    def __init__(self, height: int, width: int, seed: int | None = None):
        self.height, self.width = int(height), int(width)
        self.rng = np.random.default_rng(seed)

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, sample: dict) -> dict:
        H, W = spatial_size(sample)
        if self.height > H or self.width > W:
            raise ValueError(f"crop {self.height}x{self.width} is larger than the {H}x{W} image")
        y0 = int(self.rng.integers(0, H - self.height + 1))
        x0 = int(self.rng.integers(0, W - self.width + 1))
        return _crop(sample, x0, y0, self.height, self.width, H, W)

    def __repr__(self):
        return f"RandomCrop({self.height}, {self.width})"
