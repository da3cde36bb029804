"""Pieces shared by the online methods: CSF parameters from a method's fields, the per-frame
CSF mask (computed once per frame and prediction, whichever method asks first), range masks
and the disparity fit."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..align import DegenerateFitError, lsq_pairs, robust_pairs
from ..ground import CSFParams, GroundError, GroundResult, csf_ground_mask
from . import base
from .base import Calibration, Frame

__all__ = ["Fallback", "as_csf_params", "csf_mask", "semantic_mask", "in_range", "fit", "FitError"]


class FitError(Exception):
    """The fit gave no usable (s, t): too few points, degenerate, or s <= 0."""


def as_csf_params(p, base: CSFParams | None = None) -> CSFParams:
    """CSFParams from None (``base``, default the paper's :class:`CSFParams`), a dict of
    overrides of ``base`` (e.g. from ``csf.size=null`` on the command line) or CSFParams.
    ``size`` may be "full"/None for the paper's full-resolution CSF."""
    base = base if base is not None else CSFParams()
    if p is None:
        return base
    if isinstance(p, CSFParams):
        return p
    d = dict(p)
    if "size" in d:
        s = d["size"]
        d["size"] = None if s in (None, "full", "none") else tuple(int(v) for v in s)
    known = {f.name for f in dataclasses.fields(CSFParams)}
    bad = set(d) - known
    if bad:
        from ..errors import InputError

        raise InputError(f"unknown CSF parameter(s) {sorted(bad)}; known: {sorted(known)}")
    return dataclasses.replace(base, **d)


def csf_mask(x: np.ndarray, frame: Frame, agl: float, calibration: Calibration,
             params: CSFParams) -> GroundResult:  # fmt: skip
    """The adapted-CSF ground mask of disparity-like ``x``, memoised in ``frame.cache`` (keyed
    by the parameters; the array is compared by identity)."""
    key = ("csf", params, calibration.scale, calibration.shift, float(agl), frame.depth_range)
    hit = frame.cache.get(key)
    if hit is not None and hit[0] is x:
        if isinstance(hit[1], GroundError):
            raise hit[1]
        return hit[1]
    try:
        res = csf_ground_mask(x, frame.camera, frame.cam_from_world, agl,
                              s_bar=calibration.scale, t_bar=calibration.shift, params=params,
                              max_depth=frame.depth_range[1])  # fmt: skip
    except GroundError as e:
        frame.cache[key] = (x, e)
        raise
    frame.cache[key] = (x, res)
    return res


def semantic_mask(frame: Frame, shape: tuple) -> np.ndarray:
    """The ground of the frame's semantic labels (road + low vegetation, the paper's Table III)
    as an (H, W) bool mask of ``shape``; a frame without labels cannot be scaled this way."""
    from .base import semantic_ground

    if frame.semantic is None:
        raise FitError("no semantic labels for the frame")
    if frame.semantic.shape != tuple(shape):
        raise FitError(f"semantic labels {frame.semantic.shape} do not match the frame {tuple(shape)}")
    return semantic_ground(frame.semantic)


def in_range(depth, depth_range) -> np.ndarray:
    d = np.asarray(depth)
    lo, hi = depth_range
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d >= lo) & (d <= hi) & (d > 0)


def fit(x, y, mask, *, robust: str | None = None, min_points: int = 2) -> tuple[float, float, int]:
    """(s, t, n) with ``s * x + t ~ y`` on ``mask``; ``robust`` = None (least squares, paper
    Eq. 4), "huber" or "tukey". Raises :class:`FitError` unless s > 0 (a disparity fit with a
    non-positive scale inverts near and far)."""
    x, y = np.asarray(x), np.asarray(y)
    if x.shape != y.shape:
        raise ValueError(f"shapes differ: {x.shape} vs {y.shape}")
    m = np.asarray(mask, bool) & np.isfinite(x) & np.isfinite(y)
    n = int(np.count_nonzero(m))
    if n < max(min_points, 2):
        raise FitError(f"{n} anchors, need {max(min_points, 2)}")
    # The pairs selected once, then converted (the values lsq_scale_shift would select).
    xs, ys = x[m].astype(np.float64, copy=False), y[m].astype(np.float64, copy=False)
    try:
        s, t = robust_pairs(xs, ys, loss=robust) if robust else lsq_pairs(xs, ys)
    except DegenerateFitError as e:
        raise FitError(str(e)) from None
    if not (np.isfinite(s) and np.isfinite(t) and s > 0):
        raise FitError(f"fit gave scale {s:.4g} (must be > 0)")
    return s, t, n


@dataclass
class Fallback:
    """Mixin of the methods that name a ``fallback``: build it lazily with the parameters it
    shares (calibration, CSF) and name the chain in the result."""

    def _fallback_result(self, rel, frame, reason: str) -> base.ScaleResult:
        if not self.fallback:
            return base.ScaleResult.failed(self.name, reason)
        fb = getattr(self, "_fb", None)
        if fb is None:
            fb = base.get_method(self.fallback, **base.accepted(self.fallback, self._shared()))
            self._fb = fb
        r = fb.recover(rel, frame)
        # A chain is named in full: "camera-height>fixed" = camera-height fell back to fixed.
        r.fallback = fb.name if not r.fallback else f"{fb.name}>{r.fallback}"
        r.reason = f"{reason}; fell back to {fb.name}" + (f" ({r.reason})" if r.reason else "")
        r.method = self.name
        if not r.ok:
            r.fallback = None
        return r

    def _shared(self) -> dict:
        return {"calibration": self.calibration, "csf": self.csf}
