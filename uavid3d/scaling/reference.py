"""Offline upper bounds that use the reference depth of the frame: ``reference-median``
(monodepth2's median scaling in depth space, for models that are not shift-invariant) and
``reference-lsq`` (least squares in disparity space, paper Eq. 4, for scale- and
shift-invariant models such as Depth Anything)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..align import DegenerateFitError, lsq_pairs, median_scale
from ..errors import InputError
from .base import (
    Frame,
    Method,
    ScaleResult,
    aligned_to_depth,
    frame_disparity,
    frame_valid_gt,
    register_method,
)


def _gt(frame: Frame, shape, name):
    """The frame's valid GT pixels (:func:`frame_valid_gt`), checked against the prediction."""
    v = frame_valid_gt(frame)
    if v is None:
        raise InputError(f"{name} needs the frame's reference depth (frame.gt_depth)")
    if v.shape != tuple(shape):
        raise ValueError(f"{name}: GT is {v.shape}, prediction is {tuple(shape)}")
    return v


@register_method
@dataclass
class ReferenceLSQ(Method):
    """``argmin_{s,t} sum (s * d_hat + t - 1/D*)^2`` over valid GT pixels in the depth range."""

    name = "reference-lsq"
    offline = True

    def recover(self, rel, frame: Frame) -> ScaleResult:
        x = frame_disparity(rel, frame)
        v = _gt(frame, x.shape, self.name)
        # The valid GT pixels gathered: the pairs lsq_scale_shift(x, 1/g, valid) selects, in
        # the same order, without five frame-sized float64 temporaries.
        xs = x.reshape(-1)[v.idx].astype(np.float64)
        ys = 1.0 / v.g
        fin = np.isfinite(xs)
        n = int(np.count_nonzero(fin))
        fin &= np.isfinite(ys)
        try:
            s, t = lsq_pairs(xs[fin], ys[fin])
        except DegenerateFitError as e:
            return ScaleResult.failed(self.name, str(e))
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
        v = _gt(frame, x.shape, self.name)
        pv = pred.reshape(-1)[v.idx]  # the valid pixels' pairs, as median_scale(pred, g, valid)
        try:
            s = median_scale(pv, v.g)
        except DegenerateFitError as e:
            return ScaleResult.failed(self.name, str(e))
        depth = np.where(np.isfinite(pred), s * pred, frame.depth_range[1]).astype(np.float32)
        n = int(np.count_nonzero(np.isfinite(pv)))
        return ScaleResult(depth, s, 0.0, n, method=self.name, space="depth")
