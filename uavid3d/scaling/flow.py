"""Optical-flow triangulation (the paper's Table II baseline): ``flow-triangulation`` and
``tandepth-flow``.

A frame and a neighbour frame of its sequence (index + 1, else - 1, by default), both with
metric poses (``cam_from_world`` after georeferencing), give depth without any GDEM: dense
optical flow (OpenCV's DIS, no learned weights) matches every pixel of the frame to one of the
neighbour, and each pair of viewing rays is triangulated in closed form (the midpoint of the
shortest segment between them). A pixel keeps its depth only where

* the forward-backward flow agrees within ``fb_tol_px`` (occlusions, mismatches),
* its rays meet at a parallax of at least ``min_parallax_deg`` (near the epipole a pixel of
  flow error is a large depth error),
* the midpoint reprojects into both images within ``max_reproj_px`` (flow off the epipolar
  line: moving objects, mismatches) and lies in front of both cameras.

The paper uses RAFT flow and the triangulation of Guizilini et al. (2022); DIS and the midpoint
are the weight-free stand-ins (an accuracy difference, not a method difference).

``flow-triangulation``: the triangulated depth itself (the paper's "Raw Triangulation" row);
pixels without a depth take the depth of the nearest pixel that has one. It ignores the
relative prediction. A frame without a neighbour, or with less than ``min_coverage`` of its
pixels triangulated, cannot be scaled (no fallback by default).

``tandepth-flow``: TanDepth's fit (paper Eq. 4, least squares of the relative disparity against
``1 / depth``) with the triangulated depths inside the depth range as the anchors in place of
the GDEM ground map, masked by the adapted CSF as in TanDepth (``use_csf=False``: the paper's
"TOF w/o CSF" row); fallback ``camera-height``.

Both need ``Frame.views``: the frame's scene (``frames`` records and ``load_rgb(frame_id)``),
which ``uavid3d evaluate`` passes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera, camera_center
from ..errors import InputError
from ..ground import GroundError
from .base import (
    Frame,
    Method,
    ScaleResult,
    aligned_to_depth,
    frame_agl,
    frame_disparity,
    load_calibration,
    register_method,
)
from .common import Fallback, FitError, as_csf_params, csf_mask, fit

__all__ = ["dis_flow", "triangulate_rays", "triangulate_flow", "FlowDepth", "flow_depth",
           "neighbour_view", "FlowTriangulation", "TanDepthFlow"]  # fmt: skip

_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
            "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}  # fmt: skip


def _gray(rgb) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim == 3:
        a = cv2.cvtColor(np.ascontiguousarray(a[..., :3]), cv2.COLOR_RGB2GRAY)
    if a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


def dis_flow(img1, img2, preset: str = "medium") -> np.ndarray:
    """Dense flow (H, W, 2) float32 from ``img1`` to ``img2`` (RGB or gray, uint8): pixel
    ``(u, v)`` of img1 matches ``(u, v) + flow[v, u]`` of img2 (OpenCV DIS)."""
    if preset not in _PRESETS:
        raise ValueError(f"DIS preset must be one of {sorted(_PRESETS)}, got {preset!r}")
    dis = cv2.DISOpticalFlow_create(_PRESETS[preset])
    return dis.calc(_gray(img1), _gray(img2), None)


def triangulate_rays(o1, d1, o2, d2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form midpoint triangulation of ray pairs ``o + lam * d`` (N, 3 each): the
    parameters (lam1, lam2) of the closest points on the two rays and their midpoint (N, 3).
    Parallel rays give NaN."""
    w = o1 - o2
    a = np.einsum("ij,ij->i", d1, d1)
    b = np.einsum("ij,ij->i", d1, d2)
    c = np.einsum("ij,ij->i", d2, d2)
    d = np.einsum("ij,ij->i", d1, w)
    e = np.einsum("ij,ij->i", d2, w)
    den = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        den = np.where(den > 1e-12 * a * c, den, np.nan)
        lam1 = (b * e - c * d) / den
        lam2 = (a * e - b * d) / den
    mid = 0.5 * (o1 + lam1[:, None] * d1 + o2 + lam2[:, None] * d2)
    return lam1, lam2, mid


def _rows_times(p: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``p @ M`` for (N, 3) ``p`` and a 3 x 3 ``M``, column by column (much faster than a
    matmul with a tiny right-hand side)."""
    return p[:, 0:1] * M[0] + p[:, 1:2] * M[1] + p[:, 2:3] * M[2]


def _reproj_error(camera: Camera, T, pts, uv) -> np.ndarray:
    pc = _rows_times(pts, T[:3, :3].T) + T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = camera.project(pc)
    return np.where(pc[:, 2] > 0, np.linalg.norm(proj - uv, axis=1), np.inf)


def triangulate_flow(camera1: Camera, T1, camera2: Camera, T2, uv1, uv2) -> dict:
    """Triangulate pixel correspondences ``uv1`` (view 1) -> ``uv2`` (view 2), (N, 2) pixel
    coordinates in the convention of ``Camera`` (pixel centres at +0.5), with the
    cameras' ``cam_from_world`` poses. Returns arrays (N,): ``depth`` (z-depth in view 1 of the
    midpoint), ``depth2`` (its z-depth in view 2), ``parallax_deg`` (angle between the rays),
    ``reproj_px`` (the larger reprojection error of the midpoint) and ``points`` (N, 3)."""
    T1 = np.asarray(T1, np.float64)
    T2 = np.asarray(T2, np.float64)

    def rays(cam: Camera, T, uv):
        uv = np.asarray(uv, np.float64)
        x = np.stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy,
                      np.ones(len(uv))], axis=1)  # fmt: skip
        return _rows_times(x, T[:3, :3])  # world direction per unit z-depth of that camera

    d1, d2 = rays(camera1, T1, uv1), rays(camera2, T2, uv2)
    o1 = np.broadcast_to(camera_center(T1), d1.shape)
    o2 = np.broadcast_to(camera_center(T2), d2.shape)
    _, _, mid = triangulate_rays(o1, d1, o2, d2)
    norms = np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1)
    cosang = np.einsum("ij,ij->i", d1, d2) / norms
    err = np.maximum(_reproj_error(camera1, T1, mid, np.asarray(uv1, np.float64)),
                     _reproj_error(camera2, T2, mid, np.asarray(uv2, np.float64)))  # fmt: skip
    return {"depth": mid @ T1[2, :3] + T1[2, 3], "depth2": mid @ T2[2, :3] + T2[2, 3],
            "parallax_deg": np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0))),
            "reproj_px": err, "points": mid}  # fmt: skip


@dataclass
class FlowDepth:
    """Triangulated depth of a frame: ``depth`` (H, W) float32 z-depth (NaN where none),
    ``valid`` (H, W) bool, and counts in ``info``."""

    depth: np.ndarray
    valid: np.ndarray
    info: dict

    @property
    def coverage(self) -> float:
        return float(self.valid.mean()) if self.valid.size else 0.0


def flow_depth(rgb1, rgb2, camera1: Camera, T1, camera2: Camera, T2, *, preset: str = "medium",
               fb_tol_px: float = 1.0, min_parallax_deg: float = 0.5,
               max_reproj_px: float = 1.0) -> FlowDepth:  # fmt: skip
    """Depth of view 1 from DIS flow to view 2 and back (module docstring for the masks)."""
    H, W = camera1.height, camera1.width
    img1 = _resized(rgb1, camera1)
    img2 = _resized(rgb2, camera2)
    fw = dis_flow(img1, img2, preset)
    bw = dis_flow(img2, img1, preset)
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    mu, mv = u + fw[..., 0], v + fw[..., 1]
    back = cv2.remap(bw, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=(np.nan, np.nan))  # fmt: skip
    fb = np.linalg.norm(fw + back, axis=2)
    inside = (mu >= 0) & (mu <= camera2.width - 1) & (mv >= 0) & (mv <= camera2.height - 1)
    ok_fb = inside & (fb <= fb_tol_px)
    uv1 = np.stack([u.ravel(), v.ravel()], axis=1) + 0.5  # array index -> pixel centre
    uv2 = np.stack([mu.ravel(), mv.ravel()], axis=1) + 0.5
    tri = triangulate_flow(camera1, T1, camera2, T2, uv1, uv2)
    with np.errstate(invalid="ignore"):
        ok_geo = ((tri["parallax_deg"] >= min_parallax_deg) & (tri["reproj_px"] <= max_reproj_px)
                  & (tri["depth"] > 0) & (tri["depth2"] > 0)).reshape(H, W)  # fmt: skip
    valid = ok_fb & ok_geo
    depth = np.where(valid, tri["depth"].reshape(H, W), np.nan).astype(np.float32)
    n = H * W
    info = {"n_pixels": n, "n_fb_ok": int(ok_fb.sum()), "n_geo_ok": int(ok_geo.sum()),
            "n_valid": int(valid.sum()), "coverage": float(valid.sum() / n),
            "baseline_m": float(np.linalg.norm(camera_center(T1) - camera_center(T2)))}  # fmt: skip
    return FlowDepth(depth, valid, info)


def _resized(rgb, camera: Camera) -> np.ndarray:
    a = np.asarray(rgb)
    if a.shape[:2] != (camera.height, camera.width):
        a = cv2.resize(a, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return a


def neighbour_view(views, frame: Frame, offsets=(1, -1)):
    """The record of the first frame of ``frame``'s sequence at ``index + o`` for ``o`` in
    ``offsets`` in ``views.frames``, or None."""
    by_index = {r.index: r for r in getattr(views, "frames", ()) if r.sequence == frame.sequence}
    for o in offsets:
        rec = by_index.get(frame.index + int(o))
        if rec is not None and rec.frame_id != frame.frame_id:
            return rec
    return None


def _nearest_fill(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``depth`` with every invalid pixel set to the depth of its nearest valid pixel."""
    from scipy.ndimage import distance_transform_edt

    if valid.all():
        return depth
    _, (r, c) = distance_transform_edt(~valid, return_indices=True)
    return depth[r, c]


class FlowError(Exception):
    """No triangulated depth for the frame (no neighbour, no images, too little coverage)."""


@dataclass
class _FlowParams:
    """Fields shared by the flow methods, and the per-frame (memoised) triangulation."""

    offsets: tuple = (1, -1)
    preset: str = "medium"
    fb_tol_px: float = 1.0
    min_parallax_deg: float = 0.5
    max_reproj_px: float = 1.0
    min_coverage: float = 0.01

    def __post_init__(self):
        self.offsets = tuple(int(o) for o in self.offsets)
        if self.preset not in _PRESETS:
            raise InputError(f"DIS preset must be one of {sorted(_PRESETS)}, got {self.preset!r}")

    def frame_flow_depth(self, frame: Frame) -> FlowDepth:
        """The frame's :class:`FlowDepth`, computed once per frame and parameter set (kept in
        ``frame.cache``); raises :class:`FlowError`."""
        key = ("flow-depth", self.offsets, self.preset, self.fb_tol_px, self.min_parallax_deg,
               self.max_reproj_px)  # fmt: skip
        hit = frame.cache.get(key)
        if hit is None:
            hit = frame.cache[key] = self._compute(frame)
        if isinstance(hit, FlowError):
            raise hit
        if hit.coverage < self.min_coverage:
            raise FlowError(f"flow triangulated {hit.coverage:.1%} of the pixels, need "
                            f"{self.min_coverage:.1%}")  # fmt: skip
        return hit

    def _compute(self, frame: Frame):
        views = frame.views
        if views is None or not hasattr(views, "load_rgb"):
            return FlowError("no neighbour views for the frame (Frame.views)")
        nb = neighbour_view(views, frame, self.offsets)
        if nb is None:
            return FlowError(f"no neighbour of {frame.frame_id or 'the frame'} at index offsets "
                             f"{list(self.offsets)}")  # fmt: skip
        cam2 = nb.camera.scaled_to(frame.camera.height, frame.camera.width)
        try:
            rgb1, rgb2 = views.load_rgb(frame.frame_id), views.load_rgb(nb.frame_id)
        except Exception as e:  # a missing or unreadable image: the frame has no flow depth
            return FlowError(f"no RGB for the frame pair: {e}")
        fd = flow_depth(rgb1, rgb2, frame.camera, frame.cam_from_world, cam2, nb.cam_from_world,
                        preset=self.preset, fb_tol_px=self.fb_tol_px,
                        min_parallax_deg=self.min_parallax_deg,
                        max_reproj_px=self.max_reproj_px)  # fmt: skip
        fd.info["neighbour"] = nb.frame_id
        return fd


@register_method
@dataclass
class FlowTriangulation(_FlowParams, Method):
    """Metric depth triangulated from DIS flow to a neighbour frame (module docstring).
    Parameters: ``offsets`` (neighbour index offsets, tried in order), ``preset`` (DIS:
    ultrafast, fast, medium), ``fb_tol_px``, ``min_parallax_deg``, ``max_reproj_px``,
    ``min_coverage`` (share of triangulated pixels a frame needs)."""

    name = "flow-triangulation"

    def recover(self, rel, frame: Frame) -> ScaleResult:
        try:
            fd = self.frame_flow_depth(frame)
        except FlowError as e:
            return ScaleResult.failed(self.name, str(e))
        depth = _nearest_fill(fd.depth, fd.valid).astype(np.float32)
        return ScaleResult(depth, 1.0, 0.0, fd.info["n_valid"], method=self.name, space="depth",
                           info=dict(fd.info))  # fmt: skip


@register_method
@dataclass
class TanDepthFlow(Fallback, _FlowParams, Method):
    """TanDepth's fit with flow-triangulated anchors. Parameters: those of
    ``flow-triangulation``, plus ``calibration`` (CSF rough scaling), ``csf``, ``use_csf``,
    ``min_anchors``, ``fallback``."""

    name = "tandepth-flow"
    needs_calibration = True
    calibration: object = None
    csf: object = None
    use_csf: bool = True
    min_anchors: int = 10
    fallback: str | None = "camera-height"

    def __post_init__(self):
        _FlowParams.__post_init__(self)
        self.calibration = load_calibration(self.calibration)
        self.csf = as_csf_params(self.csf)

    def anchors(self, x, frame: Frame) -> tuple[np.ndarray, np.ndarray, dict]:
        """The anchors (triangulated, in range, CSF ground): flat pixel indices, their
        triangulated z-depth (float64), and counts."""
        fd = self.frame_flow_depth(frame)
        lo, hi = frame.depth_range
        with np.errstate(invalid="ignore"):
            m = fd.valid & (fd.depth >= lo) & (fd.depth <= hi) & np.isfinite(x)
        info = {**fd.info, "n_in_range": int(m.sum())}
        if self.use_csf:
            agl = frame_agl(frame)
            if not np.isfinite(agl):
                raise FitError("no AGL for the CSF correction factor")
            try:
                gr = csf_mask(x, frame, agl, self.calibration, self.csf)
            except GroundError as e:
                raise FitError(f"ground segmentation failed: {e}") from None
            m &= gr.mask
            info["n_ground"] = int(m.sum())
            info["csf_cf"] = gr.cf
        idx = np.flatnonzero(m)
        return idx, fd.depth.ravel()[idx].astype(np.float64), info

    def recover(self, rel, frame: Frame) -> ScaleResult:
        x = frame_disparity(rel, frame)
        try:
            idx, z, info = self.anchors(x, frame)
            s, t, n = fit(x.ravel()[idx].astype(np.float64), 1.0 / z, np.ones(len(idx), bool),
                          min_points=self.min_anchors)  # fmt: skip
        except (FlowError, FitError) as e:
            return self._fallback_result(rel, frame, str(e))
        return ScaleResult(aligned_to_depth(s * x + t, frame.depth_range[1]), s, t, n,
                           method=self.name, info=info)  # fmt: skip
