"""The shared occlusion-aware point projector (paper: "Occlusion-aware GDEM Data Projection",
Algorithm 1).

One function, three callers: sparse depth from SfM points, dense depth from the fused MVS cloud,
and the GDEM ground map inside TanDepth.

Mechanism, exactly as in the paper:

1. transform world points into the camera (``cam_from_world``), keep ``z > 0`` and points whose
   pixel lies inside the image;
2. z-buffer: per pixel keep the nearest point (independent of point order; ties between equal
   depths pick the lowest point index);
3. occlusion test: a pixel's point is rejected when some point in the ``window`` around it is
   closer by more than ``rel_threshold * z`` (the paper's ``th_occ = 0.04 * g_i``).

Differences from the pseudo-code, on purpose:

* Algorithm 1 zeroes pixels *while* it scans them, so its output depends on the scan order; here
  every window minimum is taken over the full z-buffer before anything is rejected.
* The window: Algorithm 1 uses ``sz = (5, 7)`` (height 5, width 7), the text says
  ``h = w / 2, w = 7``. ``window=(height, width)`` is a parameter, default ``(5, 7)``.

Why it is written here and not taken from open3d/pycolmap: neither has a point projector with a
window occlusion test; open3d's ``project_to_depth_image`` is a plain z-buffer, which leaks
through surfaces for sparse points.

Speed: the z-buffer is ``np.minimum.at`` (unbuffered, order independent) and the window minimum
is one ``cv2.erode`` (a separable min filter) over the whole image, so the cost is linear in the
number of points plus one pass over the image — no sort.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Camera

__all__ = ["project_points", "ProjectionResult", "zbuffer_reference"]


@dataclass
class ProjectionResult:
    """Output of :func:`project_points` with ``return_index=True``.

    Attributes:
        depth: (H, W) float32 z-depth, 0 = empty or occluded.
        index: (H, W) int64, index of the input point shown in each pixel, -1 where empty.
        n_in_view: points in front of the camera and inside the image.
        n_occluded: pixels rejected by the occlusion test.
    """

    depth: np.ndarray
    index: np.ndarray
    n_in_view: int
    n_occluded: int


def _pixels(points, camera: Camera, cam_from_world, min_depth):
    """Linear pixel index, z (float32) and input index of the points inside the image.

    The in-image test is done without a division (``0 <= fx*x/z + cx < W`` becomes
    ``-cx*z <= fx*x < (W-cx)*z`` for z > 0), so the per-point work on points out of view is a
    few multiply-compares; only points in view are compacted and divided.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    T = np.asarray(cam_from_world, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"cam_from_world must be 4x4, got {T.shape}")
    K = camera.K
    # Python floats, not numpy float64 scalars: NEP 50 would promote float32 arrays.
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    # (3, 3) @ (3, N): BLAS on a transposed view, much faster than (N, 3) @ (3, 3).
    # float32 clouds (shifted coordinates, see the conventions) stay float32: half the memory
    # traffic; anything else is computed in float64.
    dt = np.float32 if pts.dtype == np.float32 else np.float64
    pc = T[:3, :3].astype(dt) @ pts.T.astype(dt, copy=False)
    pc += T[:3, 3:4].astype(dt)
    x, y, z = pc
    fxx = fx * x
    ok = z > min_depth
    ok &= fxx >= -cx * z
    ok &= fxx < (camera.width - cx) * z
    fyy = fy * y
    ok &= fyy >= -cy * z
    ok &= fyy < (camera.height - cy) * z
    idx = np.flatnonzero(ok)
    zi = z[idx]
    inv = 1.0 / zi
    # Clip guards the half-open bounds against rounding right at the image border.
    u = np.clip(np.floor(fxx[idx] * inv + cx), 0, camera.width - 1).astype(np.int64)
    v = np.clip(np.floor(fyy[idx] * inv + cy), 0, camera.height - 1).astype(np.int64)
    return v * camera.width + u, zi.astype(np.float32), idx


def project_points(
    points: np.ndarray,
    camera: Camera,
    cam_from_world: np.ndarray,
    *,
    window: tuple[int, int] | None = (5, 7),
    rel_threshold: float = 0.04,
    min_depth: float = 0.0,
    return_index: bool = False,
):
    """Render world points into a sparse z-depth map with the paper's occlusion test.

    Args:
        points: (N, 3) world points (float32 or float64; keep them near the origin, see the
            global shift in ``docs/conventions.md``).
        camera: undistorted pinhole :class:`~uavid3d.camera.Camera`.
        cam_from_world: 4x4 pose (OpenCV axes, COLMAP convention).
        window: occlusion window ``(height, width)`` in pixels, both odd; ``None`` turns the
            occlusion test off (plain z-buffer).
        rel_threshold: a point is occluded when a point in its window is closer by more than
            ``rel_threshold * z``.
        min_depth: points with ``z <= min_depth`` are dropped (0 keeps everything in front).
        return_index: also return the index of the point shown in each pixel.

    Returns:
        (H, W) float32 depth map, 0 = empty; or a :class:`ProjectionResult`.
    """
    H, W = camera.height, camera.width
    lin, z, src = _pixels(points, camera, cam_from_world, min_depth)
    zbuf = np.full(H * W, np.inf, dtype=np.float32)
    np.minimum.at(zbuf, lin, z)
    keep = z == zbuf[lin]  # the nearest point of its pixel (equal depths all kept)
    n_occ = 0
    if window is not None:
        wh, ww = (int(window[0]), int(window[1]))
        if wh < 1 or ww < 1 or wh % 2 == 0 or ww % 2 == 0:
            raise ValueError(f"window sides must be odd and positive, got {window}")
        # Empty pixels hold +inf, so they never win the minimum; the border is +inf too.
        wmin = cv2.erode(
            zbuf.reshape(H, W),
            np.ones((wh, ww), np.uint8),
            borderType=cv2.BORDER_CONSTANT,
            borderValue=np.inf,
        ).ravel()
        occluded = keep & ((z - wmin[lin]) > np.float32(rel_threshold) * z)
        n_occ = int(np.unique(lin[occluded]).size)
        keep &= ~occluded
    depth = np.zeros(H * W, dtype=np.float32)
    depth[lin[keep]] = z[keep]
    depth = depth.reshape(H, W)
    if not return_index:
        return depth
    index = np.full(H * W, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(index, lin[keep], src[keep])
    index[index == np.iinfo(np.int64).max] = -1
    return ProjectionResult(depth, index.reshape(H, W), int(len(lin)), n_occ)


def zbuffer_reference(
    points, camera: Camera, cam_from_world, *, window=(5, 7), rel_threshold=0.04
) -> np.ndarray:
    """Plain numpy baseline of the same mechanism, written independently of
    :func:`project_points`: (N, 3) @ R^T transform, division, argsort z-buffer, and a window
    minimum gathered per point. ``uavid3d perf`` times it beside the projector and the tests use
    it as a cross-check. Not used in the pipeline."""
    H, W = camera.height, camera.width
    T = np.asarray(cam_from_world, dtype=np.float64)
    pc = np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    pc = pc[pc[:, 2] > 0]
    uv = pc[:, :2] / pc[:, 2:3] @ camera.K[:2, :2].T + camera.K[:2, 2]
    u, v = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    lin = (v[ok] * W + u[ok]).astype(np.int64)
    z = pc[ok, 2].astype(np.float32)
    order = np.argsort(-z, kind="stable")  # far to near: the nearest is written last
    zbuf = np.zeros(H * W, dtype=np.float32)
    zbuf[lin[order]] = z[order]
    zimg = zbuf.reshape(H, W)
    if window is None:
        return zimg
    wh, ww = window
    pad = np.pad(
        np.where(zimg > 0, zimg, np.inf), ((wh // 2,) * 2, (ww // 2,) * 2), constant_values=np.inf
    )
    rows, cols = np.nonzero(zimg)
    wmin = np.full(len(rows), np.inf, dtype=np.float32)
    for dy in range(wh):
        for dx in range(ww):
            np.minimum(wmin, pad[rows + dy, cols + dx], out=wmin)
    zc = zimg[rows, cols]
    occ = (zc - wmin) > np.float32(rel_threshold) * zc
    out = zimg.copy()
    out[rows[occ], cols[occ]] = 0.0
    return out
