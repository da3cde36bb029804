"""Affine and bilinear helpers for rasters (DEM nodes, geoid grids)."""

from __future__ import annotations

import numpy as np

__all__ = ["affine", "affine_inv", "bilinear"]


def bilinear(a, r, c) -> np.ndarray:
    """Bilinear interpolation of grid ``a`` at fractional (row, col) of the node centres; NaN
    outside the grid or next to a NaN node."""
    r = np.asarray(r, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    H, W = a.shape
    # Accept the last row/column exactly (r == H-1) by clamping the cell index.
    r0 = np.clip(np.floor(r), 0, max(H - 2, 0)).astype(np.int64)
    c0 = np.clip(np.floor(c), 0, max(W - 2, 0)).astype(np.int64)
    fr, fc = r - r0, c - c0
    inside = (r >= -1e-9) & (r <= H - 1 + 1e-9) & (c >= -1e-9) & (c <= W - 1 + 1e-9)
    r1 = np.minimum(r0 + 1, H - 1)
    c1 = np.minimum(c0 + 1, W - 1)
    v = (a[r0, c0] * (1 - fr) * (1 - fc) + a[r0, c1] * (1 - fr) * fc
         + a[r1, c0] * fr * (1 - fc) + a[r1, c1] * fr * fc)  # fmt: skip
    return np.where(inside, v, np.nan)


def affine(coeffs, x, y):
    """(x', y') = A (x, y, 1) for rasterio/affine coefficients (a, b, c, d, e, f); written out
    because ``Affine * arrays`` is deprecated in affine 2.x."""
    a, b, c, d, e, f = coeffs[:6]
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    return a * x + b * y + c, d * x + e * y + f


def affine_inv(coeffs):
    from affine import Affine

    return tuple(~Affine(*coeffs[:6]))[:6]
