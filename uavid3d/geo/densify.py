"""Densification of a DEM: triangles in grid-index space, then area-weighted seeded samples."""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["grid_triangles", "densify"]


def grid_triangles(valid: np.ndarray) -> np.ndarray:
    """Triangles of a raster's nodes, built in grid-index space: each cell with four valid
    corners gives two triangles (split along the (i, j)-(i+1, j+1) diagonal), a cell with three
    gives one. No triangle spans more than one cell, so nodata holes and concave borders stay
    empty -- a Delaunay over the reprojected nodes would fill the convex hull with slivers.

    Args:
        valid: (rows, cols) bool.
    Returns:
        (T, 3) int64 indices into the row-major flattened grid.
    """
    v = np.asarray(valid, dtype=bool)
    if v.ndim != 2:
        raise ValueError(f"valid must be (rows, cols), got {v.shape}")
    R, C = v.shape
    if R < 2 or C < 2:
        return np.zeros((0, 3), np.int64)
    idx = np.arange(R * C).reshape(R, C)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]  # a b / c d
    va, vb, vc, vd = v[:-1, :-1], v[:-1, 1:], v[1:, :-1], v[1:, 1:]
    tris = []
    # Full cells: (a, b, d) and (a, d, c).
    full = va & vb & vc & vd
    tris += [np.stack([a[full], b[full], d[full]], 1), np.stack([a[full], d[full], c[full]], 1)]
    # Three-corner cells: the triangle of the three valid corners.
    three = (va.astype(int) + vb + vc + vd) == 3
    for miss, keep in ((va, (b, d, c)), (vb, (a, d, c)), (vc, (a, b, d)), (vd, (a, b, c))):
        m = three & ~miss
        tris.append(np.stack([k[m] for k in keep], 1))
    return np.concatenate(tris).astype(np.int64)


def densify(nodes: np.ndarray, triangles: np.ndarray, density: float = 0.05, *, seed: int = 0,
            area: str = "surface", chunk: int = 1 << 20) -> np.ndarray:  # fmt: skip
    """Sample points on a triangulated surface at ``density`` points per square metre.

    Allocation is area-weighted and systematic: triangle i gets ``floor(D_i + u) - floor(D_{i-1}
    + u)`` points, with ``D_i`` the cumulative expected count and one seeded ``u ~ U[0, 1)``; so
    the total is ``round(density * area)`` within one, every triangle gets the floor or the ceil
    of its expectation (no holes from random clustering) and the result is reproducible. Inside
    a triangle the positions are uniform (``sqrt`` barycentric trick), seeded. CloudCompare's
    "sample points on mesh" (what the paper used) does the same with plain random allocation;
    no library here offers it (open3d's sampler takes a count, not a density, and no seed
    offset per chunk), so it is written out.

    Args:
        nodes: (M, 3) world coordinates (float64).
        triangles: (T, 3) int indices into ``nodes`` (from :func:`grid_triangles`).
        density: points per m^2.
        area: ``"surface"`` (3D triangle area, CloudCompare's convention) or ``"horizontal"``
            (map-view area: uniform density seen from above).
    Returns:
        (N, 3) float64 points.
    """
    if not density > 0:
        raise InputError(f"density must be > 0 points/m^2, got {density}")
    if area not in ("surface", "horizontal"):
        raise ValueError(f"area must be 'surface' or 'horizontal', got {area!r}")
    P = np.asarray(nodes, dtype=np.float64)
    T = np.asarray(triangles, dtype=np.int64)
    if len(T) == 0:
        return np.zeros((0, 3))
    e1 = P[T[:, 1]] - P[T[:, 0]]
    e2 = P[T[:, 2]] - P[T[:, 0]]
    if area == "surface":
        A = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    else:
        A = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    rng = np.random.default_rng(seed)
    u = rng.random()
    cum = np.floor(np.cumsum(A * density) + u)
    counts = np.diff(np.concatenate([[np.floor(u)], cum])).astype(np.int64)
    tri_of = np.repeat(np.arange(len(T)), counts)
    out = np.empty((len(tri_of), 3))
    for k, s in enumerate(range(0, len(tri_of), chunk)):
        ti = tri_of[s : s + chunk]
        r = np.random.default_rng([seed, k]).random((len(ti), 2))
        sq = np.sqrt(r[:, 0:1])
        w1 = sq * (1 - r[:, 1:2])
        w2 = sq * r[:, 1:2]
        out[s : s + chunk] = P[T[ti, 0]] + w1 * e1[ti] + w2 * e2[ti]
    return out

