"""CPU multi-view stereo for oblique, forward-moving UAV video: a plane sweep with ZNCC and a
per-pixel refinement, written by hand.

Why by hand: no CPU multi-view stereo is available from the package registries for this stack
(pycolmap's PatchMatch needs CUDA -- ``patch_match_stereo`` raises on the PyPI build -- and
open3d / OpenCV have two-view rectified stereo only, which does not fit forward motion, where
the epipoles lie inside or near the image and rectification degenerates). Its output is written
as COLMAP depth and normal maps, so that pycolmap's own ``stereo_fusion`` (which runs on CPU)
fuses them exactly as it fuses PatchMatch output.

Algorithm, per reference view (all kernels are OpenCV / numpy over whole images):

1. **Coarse sweep** at ``sweep_scale`` (default half resolution): fronto-parallel planes
   uniform in inverse depth between the view's depth range (from its sparse points), as many as
   needed for at most ``max_step_px`` of image motion between planes in the widest source.
   Each source image is warped onto each plane with the plane-induced homography
   ``H = K_j (R + t n^T / d) K_i^-1`` for the plane ``n^T X = d`` in the reference camera
   (``[R | t]`` = source from reference; the textbook ``R - t n^T / d`` writes the plane as
   ``n^T X + d = 0``), conjugated by the half-pixel shift between our pixel centres and
   OpenCV's (``cv2.warpPerspective``).
2. **Cost**: zero-mean normalised cross-correlation over a small window, from box filters
   (``cv2.boxFilter`` of J, J^2, I*J; the reference moments once per view); per plane the
   costs ``1 - ZNCC`` of the sources are aggregated robustly as the mean of the best ``k``
   (occlusions in forward motion hide a surface from some neighbours, never from all).
3. **Winner-take-all** with a running minimum (no cost volume in memory) and a parabola through
   the neighbouring planes (sub-plane inverse depth).
4. **Refinement** at full resolution: per pixel a few inverse depths around the coarse one,
   each source sampled through the per-pixel depth (``cv2.remap``; the window then follows the
   local surface slant instead of a fronto-parallel plane), again WTA + parabola.
5. Pixels are dropped with a low ZNCC, too little texture, a minimum on the border of the
   refinement window, or too little parallax (near the focus of expansion of forward flight a
   tenth of a pixel is a large depth error); the multi-view geometric consistency check and
   the normals follow in :mod:`uavid3d.mvs.geometry`.

Cost on the 2-core machine, 512x1024 with 4 sources: ~1.8 CPU-seconds per frame
(~100-160 planes at half resolution, 7 refinement hypotheses at full resolution).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera

__all__ = ["SweepParams", "View", "sweep_view", "to_gray"]

# OpenCV puts pixel centres at integer indices, our conventions at +0.5: index = coord - 0.5.
_S = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]])
_S_INV = np.linalg.inv(_S)


@dataclass
class SweepParams:
    sweep_scale: float = 0.5
    window_coarse: int = 5
    window_fine: int = 7
    max_step_px: float = 1.0
    min_planes: int = 24
    max_planes: int = 160
    best_k: int = 2
    refine: bool = True
    refine_steps: int = 3  # hypotheses on each side of the coarse inverse depth
    refine_step: float = 0.5  # in coarse plane steps
    min_zncc: float = 0.5
    min_std: float = 0.002  # grey levels in [0, 1]; below: no texture, no depth
    # Relative depth change per pixel of image motion in the source with the most parallax;
    # above it a sub-pixel matching error is a large depth error (near the focus of expansion
    # of forward flight, where rays of the views are almost parallel): no depth there.
    max_rel_err_px: float = 0.2


@dataclass
class View:
    """One image with its camera (+0.5 convention) and ``cam_from_world``."""

    gray: np.ndarray  # (H, W) float32 in [0, 1]
    camera: Camera
    pose: np.ndarray


def to_gray(rgb: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    return g.astype(np.float32) / 255.0


def _resize_view(v: View, scale: float) -> View:
    if scale == 1.0:
        return v
    W = max(8, int(round(v.camera.width * scale)))
    H = max(8, int(round(v.camera.height * scale)))
    g = cv2.resize(v.gray, (W, H), interpolation=cv2.INTER_AREA)
    return View(g, v.camera.resize(W, H), v.pose)


def _moments(img, win):
    """Window mean and 1 / standard deviation of the reference (0 where flat), and variance."""
    k = (win, win)
    mu = cv2.boxFilter(img, -1, k, borderType=cv2.BORDER_REFLECT)
    e2 = cv2.boxFilter(cv2.multiply(img, img), -1, k, borderType=cv2.BORDER_REFLECT)
    var = np.maximum(e2 - mu * mu, 0)
    inv_sd = np.where(var > 1e-8, 1.0 / np.sqrt(np.maximum(var, 1e-8)), 0).astype(np.float32)
    return mu, inv_sd, var


_INVALID = np.float32(4.0)  # cost of a source whose window leaves its image (1 - ZNCC <= 2)


def _zncc_cost(ref, mu_i, inv_sd_i, J, valid, win):
    """1 - ZNCC of reference ``ref`` (moments given) and warped J; ``_INVALID`` where ``valid`` is 0
    (the window leaves the source image)."""
    k = (win, win)
    mu_j = cv2.boxFilter(J, -1, k, borderType=cv2.BORDER_REFLECT)
    e_jj = cv2.boxFilter(cv2.multiply(J, J), -1, k, borderType=cv2.BORDER_REFLECT)
    e_ij = cv2.boxFilter(cv2.multiply(ref, J), -1, k, borderType=cv2.BORDER_REFLECT)
    var_j = cv2.max(cv2.subtract(e_jj, cv2.multiply(mu_j, mu_j)), 1e-8)
    cov = cv2.subtract(e_ij, cv2.multiply(mu_i, mu_j))
    zncc = cv2.multiply(cv2.multiply(cov, inv_sd_i), cv2.pow(var_j, -0.5))
    cost = cv2.subtract(1.0, zncc)
    np.copyto(cost, _INVALID, where=valid == 0)
    return cost


def _best_k_mean(costs: list[np.ndarray], k: int) -> np.ndarray:
    """Mean of the ``k`` lowest valid costs per pixel (fewer where fewer sources see the pixel:
    at the image borders of forward flight only the views behind do; ``_INVALID`` where none),
    by running insertion (k is 1..3; ~10x faster than np.partition over a stacked axis)."""
    k = min(k, len(costs))
    best = [np.full_like(costs[0], _INVALID) for _ in range(k)]
    for c in costs:
        cur = c
        for j in range(k):
            lo = cv2.min(best[j], cur)
            cur = cv2.max(best[j], cur)
            best[j] = lo
    acc = np.zeros_like(costs[0])
    cnt = np.zeros_like(costs[0])
    for b in best:
        v = (b < _INVALID).astype(np.float32)
        acc += b * v
        cnt += v
    out = acc / np.maximum(cnt, 1)
    np.copyto(out, _INVALID, where=cnt == 0)
    return out


def _border_mask(shape, r):
    """Ones with a zero border of ``r`` pixels: warped like its image, it marks where a whole
    matching window stays inside that image (no box filter of a warped mask needed)."""
    m = np.zeros(shape, np.uint8)
    H, W = shape
    m[r : H - r, r : W - r] = 1
    return m


def _plane_count(ref: View, srcs: list[View], inv_lo, inv_hi, max_step_px):
    """Planes needed so that between neighbouring inverse depths no sampled reference pixel
    moves by more than ``max_step_px`` in any source."""
    cam = ref.camera
    us = np.linspace(0.5, cam.width - 0.5, 7)
    vs = np.linspace(0.5, cam.height - 0.5, 5)
    u, v = np.meshgrid(us, vs)
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)
    rays = rays.reshape(-1, 3)
    worst = 0.0
    for s in srcs:
        rel = s.pose @ np.linalg.inv(ref.pose)
        R, t = rel[:3, :3], rel[:3, 3]
        A = rays @ R.T @ s.camera.K.T  # x_j ~ K (R X + t) / d with X = ray * d
        B = s.camera.K @ t
        pts = []
        for rho in (inv_lo, inv_hi):
            q = A + rho * B
            pts.append(q[:, :2] / np.maximum(q[:, 2:], 1e-9))
        worst = max(worst, float(np.nanmax(np.linalg.norm(pts[1] - pts[0], axis=1))))
    return int(np.ceil(worst / max_step_px)) + 1


def _parabola(cm, c0, cp):
    """Sub-sample offset of the minimum of a parabola through (-1, cm), (0, c0), (1, cp)."""
    den = cm - 2 * c0 + cp
    off = np.where(den > 1e-9, 0.5 * (cm - cp) / np.maximum(den, 1e-9), 0.0)
    return np.clip(off, -0.5, 0.5).astype(np.float32)


def _coarse(ref: View, srcs: list[View], inv: np.ndarray, p: SweepParams):
    H, W = ref.gray.shape
    win = p.window_coarse
    img = ref.gray
    mu_i, inv_sd_i, var_i = _moments(img, win)
    Kr_inv = np.linalg.inv(ref.camera.K)
    n = np.array([0.0, 0.0, 1.0])
    borders = [_border_mask(s.gray.shape, win // 2 + 1) for s in srcs]
    rels = [s.pose @ np.linalg.inv(ref.pose) for s in srcs]
    best = np.full((H, W), np.inf, np.float32)
    best_k = np.zeros((H, W), np.int32)
    c_minus = np.full((H, W), np.inf, np.float32)
    c_plus = np.full((H, W), np.inf, np.float32)
    prev = np.full((H, W), np.inf, np.float32)
    inv_map = cv2.WARP_INVERSE_MAP
    for k, rho in enumerate(inv):
        costs = []
        for s, rel, border in zip(srcs, rels, borders, strict=True):
            R, t = rel[:3, :3], rel[:3, 3]
            # Plane n.X = 1/rho in the reference camera: H = K_j (R + t n^T rho) K_i^-1.
            Hm = s.camera.K @ (R + rho * np.outer(t, n)) @ Kr_inv
            M = _S_INV @ Hm @ _S
            J = cv2.warpPerspective(s.gray, M, (W, H), flags=cv2.INTER_LINEAR | inv_map,
                                    borderMode=cv2.BORDER_CONSTANT)  # fmt: skip
            val = cv2.warpPerspective(border, M, (W, H), flags=cv2.INTER_NEAREST | inv_map,
                                      borderMode=cv2.BORDER_CONSTANT)  # fmt: skip
            costs.append(_zncc_cost(img, mu_i, inv_sd_i, J, val, win))
        c = _best_k_mean(costs, p.best_k)
        # Running WTA that also keeps the costs of the planes on either side of the winner.
        np.copyto(c_plus, c, where=best_k == k - 1)
        better = c < best
        np.copyto(best, c, where=better)
        np.copyto(best_k, np.int32(k), where=better)
        np.copyto(c_minus, prev, where=better)
        np.copyto(c_plus, np.float32(np.inf), where=better)
        prev = c
    step = float(inv[1] - inv[0]) if len(inv) > 1 else 0.0
    inner = np.isfinite(c_minus) & np.isfinite(c_plus)
    off = np.where(inner, _parabola(np.where(inner, c_minus, 0), best, np.where(inner, c_plus, 0)), 0)
    rho = inv[best_k].astype(np.float32) + off * step
    return rho, best, var_i


def _refine(ref: View, srcs: list[View], rho0: np.ndarray, step: float, p: SweepParams):
    H, W = ref.gray.shape
    win = p.window_fine
    img = ref.gray
    mu_i, inv_sd_i, var_i = _moments(img, win)
    rays = ref.camera.rays().astype(np.float32)
    r = win // 2 + 1
    pre = []
    for s in srcs:
        rel = s.pose @ np.linalg.inv(ref.pose)
        R, t = rel[:3, :3], rel[:3, 3]
        # x_j ~ A + rho B per pixel, with A = K_j R ray and B = K_j t (X = ray / rho).
        A = rays @ (s.camera.K @ R).T.astype(np.float32)
        B = (s.camera.K @ t).astype(np.float32)
        pre.append((s, [np.ascontiguousarray(A[:, :, i]) for i in range(3)], B))
    offsets = np.arange(-p.refine_steps, p.refine_steps + 1) * (p.refine_step * step)
    # Image motion per unit inverse depth at the coarse estimate, the best over the sources.
    sens = np.zeros((H, W), np.float32)
    for _, (a0, a1, a2), B in pre:
        w = a2 + rho0 * B[2]
        w = np.where(np.abs(w) > 1e-6, w, 1e-6)
        du = (B[0] * w - (a0 + rho0 * B[0]) * B[2]) / (w * w)
        dv = (B[1] * w - (a1 + rho0 * B[1]) * B[2]) / (w * w)
        sens = np.maximum(sens, np.hypot(du, dv))
    all_c = []
    for off in offsets:
        rho = rho0 + np.float32(off)
        costs = []
        for s, (a0, a1, a2), B in pre:
            w = a2 + rho * B[2]
            ok = w > 1e-6
            inv_w = 1.0 / np.where(ok, w, 1.0)
            mx = (a0 + rho * B[0]) * inv_w - 0.5  # OpenCV index = coordinate - 0.5
            my = (a1 + rho * B[1]) * inv_w - 0.5
            mx[~ok] = -1e4
            J = cv2.remap(s.gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            hs, ws = s.gray.shape
            inside = (mx >= r) & (my >= r) & (mx <= ws - 1 - r) & (my <= hs - 1 - r)
            costs.append(_zncc_cost(img, mu_i, inv_sd_i, J, inside, win))
        all_c.append(_best_k_mean(costs, p.best_k))
    C = np.stack(all_c)
    k = C.argmin(axis=0)
    best = np.take_along_axis(C, k[None], 0)[0]
    km = np.clip(k - 1, 0, len(offsets) - 1)
    kp = np.clip(k + 1, 0, len(offsets) - 1)
    cm = np.take_along_axis(C, km[None], 0)[0]
    cp = np.take_along_axis(C, kp[None], 0)[0]
    inner = (k > 0) & (k < len(offsets) - 1)
    off = np.where(inner, _parabola(cm, best, cp), 0)
    dstep = p.refine_step * step
    rho = rho0 + (offsets[k] + off * dstep).astype(np.float32)
    # A minimum on the border of the search window is not a minimum: no depth there.
    rho[~inner] = 0
    return rho.astype(np.float32), best, var_i, sens


def sweep_view(ref: View, srcs: list[View], depth_range: tuple[float, float],
               params: SweepParams | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Depth map (H, W) float32 (0 = none) and its matching score (aggregated ZNCC, (H, W))
    of ``ref`` from ``srcs`` within ``depth_range`` (metres, z-depth)."""
    p = params or SweepParams()
    if not srcs:
        raise ValueError("a reference view needs at least one source view")
    dmin, dmax = float(depth_range[0]), float(depth_range[1])
    if not (0 < dmin < dmax):
        raise ValueError(f"bad depth range {depth_range}")
    inv_lo, inv_hi = 1.0 / dmax, 1.0 / dmin
    rc = _resize_view(ref, p.sweep_scale)
    sc = [_resize_view(s, p.sweep_scale) for s in srcs]
    n = _plane_count(rc, sc, inv_lo, inv_hi, p.max_step_px)
    n = int(np.clip(n, p.min_planes, p.max_planes))
    inv = np.linspace(inv_lo, inv_hi, n)
    rho_c, cost_c, var_c = _coarse(rc, sc, inv, p)
    step = float(inv[1] - inv[0])
    H, W = ref.gray.shape
    if p.refine:
        rho0 = cv2.resize(rho_c, (W, H), interpolation=cv2.INTER_LINEAR)
        rho, cost, var_i, sens = _refine(ref, srcs, rho0, step, p)
    else:
        rho = cv2.resize(rho_c, (W, H), interpolation=cv2.INTER_NEAREST)
        cost = cv2.resize(cost_c, (W, H), interpolation=cv2.INTER_NEAREST)
        var_i = cv2.resize(var_c, (W, H), interpolation=cv2.INTER_NEAREST)
        sens = None
    score = (1.0 - cost).astype(np.float32)
    ok = (rho > inv_lo * 0.999) & (rho < inv_hi * 1.001) & (score >= p.min_zncc)
    ok &= var_i >= p.min_std**2
    if sens is not None:
        # relative depth error per pixel = (d rho / rho) per pixel = 1 / (rho * |dx/drho|)
        ok &= sens * rho >= 1.0 / p.max_rel_err_px
    depth = np.where(ok, 1.0 / np.where(ok, rho, 1.0), 0).astype(np.float32)
    return depth, np.where(ok, score, 0).astype(np.float32)
