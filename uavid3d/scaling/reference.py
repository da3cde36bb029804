"""Offline upper bounds that use the reference depth of the frame: ``reference-median``
(monodepth2's median scaling in depth space, for models that are not shift-invariant) and
``reference-lsq`` (least squares in disparity space, paper Eq. 4, for scale- and
shift-invariant models such as Depth Anything)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..align import DegenerateFitError, lsq_scale_shift, median_scale
from ..errors import InputError
from ..metrics import valid_mask
from .base import Frame, Method, ScaleResult, aligned_to_depth, frame_disparity, register_method


def _gt(frame: Frame, shape, name):
    if frame.gt_depth is None:
        raise InputError(f"{name} needs the frame's reference depth (frame.gt_depth)")
    g = np.asarray(frame.gt_depth, np.float64)
    if g.shape != tuple(shape):
        raise ValueError(f"{name}: GT is {g.shape}, prediction is {tuple(shape)}")
    lo, hi = frame.depth_range
    return g, valid_mask(g, min_depth=lo, max_depth=hi)


@register_method
@dataclass
class ReferenceLSQ(Method):
    """``argmin_{s,t} sum (s * d_hat + t - 1/D*)^2`` over valid GT pixels in the depth range."""

    name = "reference-lsq"
    offline = True

    def recover(self, rel, frame: Frame) -> ScaleResult:
        x = frame_disparity(rel, frame)
        g, m = _gt(frame, x.shape, self.name)
        y = np.where(m, 1.0 / np.where(m, g, 1.0), np.nan)
        try:
            s, t = lsq_scale_shift(x, y, m)
        except DegenerateFitError as e:
            return ScaleResult.failed(self.name, str(e))
        n = int(np.count_nonzero(m & np.isfinite(x)))
        return ScaleResult(aligned_to_depth(s * x + t, frame.depth_range[1]), s, t, n,
                           method=self.name)  # fmt: skip


@register_method
@dataclass
class ReferenceMedian(Method):
    """``s = median(D*) / median(D)`` in depth space (D = 1/rel for disparity predictions)."""

    name = "reference-median"
    offline = True

    def recover(self, rel, frame: Frame) -> ScaleResult:
        x = frame_disparity(rel, frame)
        with np.errstate(divide="ignore", invalid="ignore"):
            pred = np.where(np.isfinite(x) & (x > 0), 1.0 / x, np.nan)
        g, m = _gt(frame, x.shape, self.name)
        try:
            s = median_scale(pred, g, m)
        except DegenerateFitError as e:
            return ScaleResult.failed(self.name, str(e))
        depth = np.where(np.isfinite(pred), s * pred, frame.depth_range[1]).astype(np.float32)
        n = int(np.count_nonzero(m & np.isfinite(pred)))
        return ScaleResult(depth, s, 0.0, n, method=self.name, space="depth")
