"""Depth-map geometry shared by the MVS back-ends: normals from depth and the multi-view
geometric consistency check. Pixel centres at +0.5 (our conventions); camera-frame normals
point towards the camera, like COLMAP's normal maps."""

from __future__ import annotations

import cv2
import numpy as np

from ..camera import Camera

__all__ = ["normals_from_depth", "consistency_check", "transfer_maps"]


def normals_from_depth(depth: np.ndarray, camera: Camera, *, step: int = 2,
                       smooth: int = 5, max_rel_jump: float = 0.03,
                       min_support: float = 0.3) -> np.ndarray:  # fmt: skip
    """Camera-frame unit normals (H, W, 3) of a z-depth map, 0 where they cannot be estimated.

    The camera-frame points are smoothed with a validity-weighted box filter (``smooth`` px;
    MVS maps have holes) before central differences over ``±step`` px, because per-pixel
    differences of an MVS depth map are too noisy for the 10 degree normal test of COLMAP's
    fusion. A pixel gets no normal where less than ``min_support`` of a smoothing window is
    valid at it or at the difference ends, or across an occlusion edge: inverse depth is linear
    in the pixel coordinates on any plane, so its second difference over ``±step`` stays below
    ``max_rel_jump`` on smooth surfaces of any slant and exceeds it across a depth jump.
    """
    d = np.asarray(depth, dtype=np.float32)
    H, W = d.shape
    valid = (d > 0).astype(np.float32)
    P = camera.rays().astype(np.float32) * d[:, :, None]
    k = (smooth, smooth)
    wsum = cv2.boxFilter(valid, -1, k, normalize=True, borderType=cv2.BORDER_CONSTANT)
    Ps = np.stack([cv2.boxFilter(P[:, :, c] * valid, -1, k, normalize=True,
                                 borderType=cv2.BORDER_CONSTANT) for c in range(3)], -1)  # fmt: skip
    Ps /= np.maximum(wsum, 1e-6)[:, :, None]
    sup = wsum >= min_support
    s = step
    du = np.zeros_like(Ps)
    dv = np.zeros_like(Ps)
    du[:, s:-s] = Ps[:, 2 * s:] - Ps[:, : -2 * s]
    dv[s:-s] = Ps[2 * s:] - Ps[: -2 * s]
    ok = sup & (d > 0)
    ends = np.zeros_like(sup)
    ends[s:-s, s:-s] = (sup[s:-s, 2 * s:] & sup[s:-s, : -2 * s] & sup[2 * s:, s:-s]
                        & sup[: -2 * s, s:-s])  # fmt: skip
    ok &= ends
    n = np.cross(dv, du)  # (down x right) points towards the camera for a fronto-parallel plane
    norm = np.linalg.norm(n, axis=2)
    ok &= norm > 0
    rho = np.where(sup, 1.0 / np.maximum(Ps[:, :, 2], 1e-6), 0).astype(np.float32)
    c2u = np.zeros_like(rho)
    c2v = np.zeros_like(rho)
    c2u[:, s:-s] = rho[:, 2 * s:] + rho[:, : -2 * s] - 2 * rho[:, s:-s]
    c2v[s:-s] = rho[2 * s:] + rho[: -2 * s] - 2 * rho[s:-s]
    ok &= np.maximum(np.abs(c2u), np.abs(c2v)) <= max_rel_jump * rho
    # The pixel's own depth must agree with the smoothed surface it gets the normal of.
    ok &= np.abs(Ps[:, :, 2] - d) <= max_rel_jump * np.maximum(d, 1e-6)
    n = np.where(ok[:, :, None], n / np.maximum(norm, 1e-12)[:, :, None], 0)
    # Orient towards the camera (n . P < 0).
    flip = (n * P).sum(axis=2) > 0
    n[flip] *= -1
    return n.astype(np.float32)


def transfer_maps(camera_i: Camera, T_i, camera_j: Camera, T_j, depth_i: np.ndarray):
    """Where each pixel of view i lands in view j: (u_j, v_j, z_j) arrays (H_i, W_i), in
    continuous pixel coordinates (+0.5 convention) and camera-j z-depth."""
    rel = T_j @ np.linalg.inv(T_i)
    R, t = rel[:3, :3].astype(np.float32), rel[:3, 3].astype(np.float32)
    rays = camera_i.rays().astype(np.float32)
    P = rays * depth_i[:, :, None]
    Q = P @ R.T + t
    z = Q[:, :, 2]
    zs = np.where(z > 1e-6, z, np.nan)
    K = camera_j.K
    u = K[0, 0] * Q[:, :, 0] / zs + K[0, 2]
    v = K[1, 1] * Q[:, :, 1] / zs + K[1, 2]
    return u.astype(np.float32), v.astype(np.float32), z.astype(np.float32)


def consistency_check(name: str, depths: dict, cameras: dict, poses: dict, neighbours: list,
                      *, max_reproj_px: float = 1.0, max_rel_depth: float = 0.01,
                      min_consistent: int = 1) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Forward-backward geometric consistency of view ``name`` against ``neighbours``.

    A pixel x of view i with depth d is consistent with view j when the point X(x, d), projected
    into j, meets j's depth map at a point that projects back within ``max_reproj_px`` of x with
    a depth within ``max_rel_depth`` of d. Returns (number of consistent views (H, W) int,
    mean of the consistent back-projected depths (H, W) float32, 0 where none).
    """
    di = depths[name]
    ci, Ti = cameras[name], poses[name]
    H, W = di.shape
    count = np.zeros((H, W), np.int32)
    acc = np.zeros((H, W), np.float32)
    ui, vi = ci.pixel_grid()
    for nb in neighbours:
        dj = depths.get(nb)
        if dj is None:
            continue
        cj, Tj = cameras[nb], poses[nb]
        u, v, z = transfer_maps(ci, Ti, cj, Tj, di)
        # Sample j's depth at the pixel the point falls in (nearest, OpenCV index = coord - .5).
        mx, my = np.nan_to_num(u - 0.5, nan=-10), np.nan_to_num(v - 0.5, nan=-10)
        dj_s = cv2.remap(dj, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)  # fmt: skip
        # Back-project j's point: it sits on the centre of the pixel that was sampled.
        uj = np.floor(np.nan_to_num(u, nan=-10)) + 0.5
        vj = np.floor(np.nan_to_num(v, nan=-10)) + 0.5
        Kj = cj.K
        Xj = np.stack([(uj - Kj[0, 2]) / Kj[0, 0] * dj_s, (vj - Kj[1, 2]) / Kj[1, 1] * dj_s,
                       dj_s], -1).astype(np.float32)  # fmt: skip
        rel = Ti @ np.linalg.inv(Tj)
        Xi = Xj @ rel[:3, :3].T.astype(np.float32) + rel[:3, 3].astype(np.float32)
        zi = Xi[:, :, 2]
        zsafe = np.where(zi > 1e-6, zi, np.nan)
        ub = ci.fx * Xi[:, :, 0] / zsafe + ci.cx
        vb = ci.fy * Xi[:, :, 1] / zsafe + ci.cy
        err = np.hypot(ub - ui, vb - vi)
        ok = (dj_s > 0) & (di > 0) & (err < max_reproj_px)
        ok &= np.abs(zi - di) < max_rel_depth * di
        ok = np.nan_to_num(ok, nan=False).astype(bool)
        count += ok
        acc += np.where(ok, zi, 0)
    mean = np.where(count > 0, acc / np.maximum(count, 1), 0).astype(np.float32)
    return count, mean
