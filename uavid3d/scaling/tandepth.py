"""``tandepth`` (paper Algorithm 1) and ``tandepth-robust``.

TanDepth: GDEM tiles near the camera -> the shared occlusion-aware projector -> sparse metric
ground map ``g~*`` (z-depth) -> adapted-CSF ground mask and range mask -> disparity ``1/g`` ->
least squares against the relative disparity -> metric depth. With fewer than ``min_anchors``
anchors (or no tiles, no AGL for the CSF, a degenerate fit) it says why in the result and uses
its named fallback (``camera-height`` by default).

The anchors are handled as a sparse list (pixel index, depth): a frame has a few hundred of
them, so masks and the fit never touch the full image; only the final depth map does.

tandepth-robust, beyond the paper: the same anchors, minus those on a depth edge of the
prediction (an anchor whose ``edge_window`` of the aligned disparity varies by more than
``edge_tol`` relative: a GDEM point that landed on a roof edge, a tree crown or the occluded
side of a wall), fitted with Tukey's biweight (IRLS from ``uavid3d.align``), which down-weights
the remaining outliers (buildings and trees in the DSM, CSF misses) instead of letting them
pull the least squares. When the CSF leaves fewer than ``min_anchors`` anchors while the GDEM
gives enough in range, the segmentation failed rather than the frame lacking ground, so it fits
all in-range anchors robustly (reported as the fallback ``unmasked-anchors``) instead of falling
back to camera-height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..ground import CSF_DETREND, CSF_FAST, CSFParams, GroundError
from ..project import project_points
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
from .common import Fallback, FitError, as_csf_params, csf_mask, fit, semantic_mask


@dataclass
class Anchors:
    """Sparse metric ground map: flat pixel indices, GDEM z-depth and the prediction there, of
    the projected GDEM points inside the depth range; ``ground``: in the CSF ground mask (all
    True without CSF)."""

    index: np.ndarray
    depth: np.ndarray
    rel: np.ndarray
    ground: np.ndarray
    info: dict

    def subset(self, m) -> Anchors:
        return Anchors(self.index[m], self.depth[m], self.rel[m], self.ground[m], self.info)


@register_method
@dataclass
class TanDepth(Fallback, Method):
    """The paper's configuration: adapted CSF at full resolution without detrending (the
    paper's :class:`~uavid3d.ground.CSFParams` defaults), occlusion window (5, 7) and 0.04,
    least squares in disparity space (paper Eq. 4), fallback ``camera-height``.

    Parameters: ``calibration`` (CSF rough scaling), ``csf`` (CSFParams, or a dict of
    overrides of the method's own CSF defaults ``csf_default``), ``use_csf``, ``semantic``
    (the ground is the frame's semantic Road + Low vegetation instead of CSF: Table III's
    semantic row; frames without labels fall back), ``min_anchors``,
    ``window``/``rel_threshold`` (occlusion test of the projector, paper (5, 7) and 0.04),
    ``fallback`` (a method name or None; it gets this method's ``csf``)."""

    name = "tandepth"
    csf_default = CSFParams()  # a class attribute, not a parameter: the variants' differ
    needs_tiles = True
    needs_calibration = True
    calibration: object = None
    csf: object = None
    use_csf: bool = True
    semantic: bool = False
    min_anchors: int = 10
    window: tuple = (5, 7)
    rel_threshold: float = 0.04
    fallback: str | None = "camera-height"

    def __post_init__(self):
        self.calibration = load_calibration(self.calibration)
        self.csf = as_csf_params(self.csf, self.csf_default)
        self.window = tuple(self.window) if self.window is not None else None

    def anchors(self, x, frame: Frame) -> Anchors:
        """The GDEM anchors of the frame that pass the range and ground masks."""
        if frame.tiles is None:
            raise FitError("no GDEM tiles for the frame")
        lo, hi = frame.depth_range
        pts = frame.tiles.query_view(frame.camera, frame.cam_from_world, hi)
        g = project_points(pts, frame.camera, frame.cam_from_world, window=self.window,
                           rel_threshold=self.rel_threshold).ravel()  # fmt: skip
        idx = np.flatnonzero(g)
        z = g[idx]
        xv = x.ravel()[idx]
        keep = (z >= lo) & (z <= hi) & np.isfinite(xv)
        info = {"n_tile_points": int(len(pts)), "n_projected": int(len(idx)),
                "n_in_range": int(np.count_nonzero(keep))}  # fmt: skip
        a = Anchors(idx[keep], z[keep].astype(np.float64), xv[keep].astype(np.float64),
                    np.ones(int(keep.sum()), bool), info)  # fmt: skip
        if self.semantic:
            a.ground = semantic_mask(frame, x.shape).ravel()[a.index]
            info["n_ground"] = int(a.ground.sum())
        elif self.use_csf:
            agl = frame_agl(frame)
            if not np.isfinite(agl):
                raise FitError("no AGL for the CSF correction factor")
            try:
                gr = csf_mask(x, frame, agl, self.calibration, self.csf)
            except GroundError as e:
                if not getattr(self, "unmasked_fallback", False):
                    raise FitError(f"ground segmentation failed: {e}") from None
                a.ground[:] = False
                info["csf_error"] = str(e)
            else:
                a.ground = gr.mask.ravel()[a.index]
                info["csf_cf"] = gr.cf
            info["n_ground"] = int(a.ground.sum())
        return a

    def _fit(self, a: Anchors, x, frame) -> tuple[float, float, int]:
        a = a.subset(a.ground)
        return fit(a.rel, 1.0 / a.depth, np.ones(len(a.rel), bool), min_points=self.min_anchors)

    def recover(self, rel, frame: Frame) -> ScaleResult:
        x = frame_disparity(rel, frame)
        try:
            a = self.anchors(x, frame)
            s, t, n = self._fit(a, x, frame)
        except FitError as e:
            return self._fallback_result(rel, frame, str(e))
        fb = a.info.pop("fallback", None)
        return ScaleResult(aligned_to_depth(s * x + t, frame.depth_range[1]), s, t, n,
                           method=self.name, fallback=fb, reason=a.info.pop("reason", ""),
                           info=a.info)  # fmt: skip



@register_method
@dataclass
class TanDepthFast(TanDepth):
    """``tandepth`` with CSF on the depth map downsampled to 64x128 (area average) and its mask
    brought back to full size (nearest): the paper's Discussion speed-up ("CSF Speed-up"; there
    253 -> 90 ms, SqRel +0.004, RMSE +0.035 on Oveselu), with CSF's cost bounded (protocol 1.2,
    :data:`uavid3d.ground.CSF_FAST`: at most 6144 cloth nodes, 30 iterations of time step 1.0).
    Synthetic Table I (docs/protocol.md): AbsRel within 0.0003 of ``tandepth`` on flat-urban
    and hilly-mixed, hilly-lake a/b -0.034 / -0.009 (0.050 / 0.040: the cloth settles on the
    hills within its iterations, where the paper's does not)."""

    name = "tandepth-fast"
    csf_default = CSF_FAST


@register_method
@dataclass
class TanDepthDetrend(TanDepth):
    """``tandepth-fast`` plus the terrain's quadratic trend removed before CSF
    (:func:`uavid3d.ground.detrend_terrain`; not in the paper): the official CSF drops most of
    a sloped ground (an analytic 30 % slope: the paper's CSF keeps 22 % of the ground, this
    98 %, AbsRel 0.034 -> 0.0155; tests/test_paper_configuration.py). Differences from the
    paper: CSF at 64x128 with ``tandepth-fast``'s bounded cost, and the detrend; protocol 1.0's
    ``tandepth`` (with an unbounded CSF). Synthetic Table I (docs/protocol.md): AbsRel within
    0.0002 of ``tandepth`` on flat-urban and hilly-mixed, hilly-lake a/b -0.035 / -0.013
    (0.049 / 0.035 instead of 0.084 / 0.048): the hills are where the detrend matters."""

    name = "tandepth-detrend"
    csf_default = CSF_DETREND

def _window_range(x: np.ndarray, index: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """min and max of ``x`` over the k x k window around each flat pixel index (clipped at the
    border; NaN ignored), gathered only at those pixels."""
    H, W = x.shape
    r, c = np.divmod(index, W)
    h = k // 2
    lo = np.full(len(index), np.inf)
    hi = np.full(len(index), -np.inf)
    for dr in range(-h, h + 1):
        rr = np.clip(r + dr, 0, H - 1)
        for dc in range(-h, h + 1):
            v = x[rr, np.clip(c + dc, 0, W - 1)]
            lo = np.fmin(lo, v)
            hi = np.fmax(hi, v)
    return lo, hi


@register_method
@dataclass
class TanDepthRobust(TanDepth):
    """``tandepth-detrend`` (CSF at 64x128 with the quadratic detrend and, since protocol 1.2,
    a bounded cost) with edge-rejected anchors, a Tukey fit and the unmasked fallback
    (module docstring). Synthetic Table I (docs/protocol.md): AbsRel within 0.0013 of
    ``tandepth-detrend`` everywhere (hilly-lake a/b 0.050 / 0.035). ``edge_tol``: largest
    relative variation of the aligned disparity in ``edge_window`` around an anchor; ``loss``:
    "tukey" or "huber"."""

    name = "tandepth-robust"
    csf_default = CSF_DETREND
    edge_tol: float = 0.08
    edge_window: int = 5
    loss: str = "tukey"
    unmasked_fallback: bool = True

    def _fit(self, a: Anchors, x, frame) -> tuple[float, float, int]:
        if np.count_nonzero(a.ground) >= self.min_anchors or not self.unmasked_fallback:
            a = a.subset(a.ground)
        elif len(a.index) >= self.min_anchors:
            # CSF kept (almost) nothing: a failed segmentation (e.g. a lake predicted too far
            # became the "ground"), not a frame without ground. The GDEM anchors themselves
            # are still right; the robust fit below copes with those on objects.
            a.info["fallback"] = "unmasked-anchors"
            a.info["reason"] = (f"{int(a.ground.sum())} CSF ground anchors, need "
                                f"{self.min_anchors}: robust fit on all {len(a.index)} anchors")  # fmt: skip
        y = 1.0 / a.depth
        ones = np.ones(len(y), bool)
        s, t, _ = fit(a.rel, y, ones, robust=self.loss, min_points=self.min_anchors)
        # The aligned disparity s x + t is increasing in x (s > 0): its window range is
        # s * (max x - min x).
        xlo, xhi = _window_range(x, a.index, self.edge_window)
        with np.errstate(invalid="ignore", divide="ignore"):
            edge = s * (xhi - xlo) > self.edge_tol * np.abs(s * a.rel + t)
        a.info["n_edge_rejected"] = int(np.count_nonzero(edge))
        keep = ~edge
        if np.count_nonzero(keep) < self.min_anchors:
            keep = ones
        return fit(a.rel, y, keep, robust=self.loss, min_points=self.min_anchors)
