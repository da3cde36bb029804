"""Temporal smoothing of (s, t) along a video, wrapped around any disparity-space method.

Relative predictions are normalised per frame (scale- and shift-invariant models normalise each
frame on their own), so raw (s, t) of consecutive frames are not comparable. They are made so
with the normalisation of the paper's Eq. 2-3: ``rel = mu + sigma * r_hat`` with ``mu`` the
median and ``sigma`` the mean absolute deviation of ``rel``; then ``s * rel + t = s' r_hat + t'``
with ``s' = s sigma``, ``t' = t + s mu``, metric quantities that drift slowly along a flight.
The filter is causal (usable online): an exponential moving average of (s', t') with weight
``alpha`` on the new frame (``alpha_fallback`` when the base method had to fall back), reset at
a new sequence or after a gap of more than ``max_gap`` frames."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .base import (
    Frame,
    Method,
    ScaleResult,
    aligned_to_depth,
    frame_disparity,
    get_method,
    register_method,
)
from .tandepth import TanDepth


@register_method
@dataclass
class Temporal(Method):
    """``base``: method name; ``base_params``: its parameters (plus ``calibration`` and
    ``csf``, passed through when given here). Its facts are those of its base: the class
    declares the default base's (tandepth), an instance takes its own base's."""

    name = "temporal"
    needs_tiles = TanDepth.needs_tiles
    needs_calibration = TanDepth.needs_calibration
    fallback = TanDepth.fallback
    base: str = "tandepth"
    base_params: dict = field(default_factory=dict)
    calibration: object = None
    csf: object = None
    alpha: float = 0.5
    alpha_fallback: float = 0.1
    max_gap: int = 5

    def __post_init__(self):
        bp = dict(self.base_params)
        for k in ("calibration", "csf"):
            if getattr(self, k) is not None:
                bp.setdefault(k, getattr(self, k))
        self._base = get_method(self.base, **bp)
        self._state = None
        b = self._base
        self.needs_tiles, self.needs_calibration, self.fallback = (
            b.needs_tiles, b.needs_calibration, b.fallback)  # fmt: skip

    def params(self) -> dict:
        return {"base": self.base, "base_params": self._base.params(), "alpha": self.alpha,
                "alpha_fallback": self.alpha_fallback, "max_gap": self.max_gap}  # fmt: skip

    def reset(self) -> None:
        self._state = None
        self._base.reset()

    def recover(self, rel, frame: Frame) -> ScaleResult:
        r = self._base.recover(rel, frame)
        if not r.ok or r.space != "disparity":
            return r
        x = frame_disparity(rel, frame)
        v = x[np.isfinite(x)]
        mu = float(np.median(v))
        sigma = float(np.mean(np.abs(v - mu)))
        if not sigma > 0:
            return r
        sp, tp = r.scale * sigma, r.shift + r.scale * mu
        st = self._state
        if st is not None and st[0] == frame.sequence and 0 < frame.index - st[1] <= self.max_gap:
            a = self.alpha if r.fallback is None else self.alpha_fallback
            sp = (1 - a) * st[2] + a * sp
            tp = (1 - a) * st[3] + a * tp
        self._state = (frame.sequence, frame.index, sp, tp)
        s = sp / sigma
        t = tp - s * mu
        r.depth = aligned_to_depth(s * x + t, frame.depth_range[1])
        r.info = {**r.info, "raw_scale": r.scale, "raw_shift": r.shift}
        r.scale, r.shift, r.method = s, t, self.name
        return r


@register_method
@dataclass
class TanDepthTemporal(Temporal):
    """``tandepth`` with temporal smoothing."""

    name = "tandepth-temporal"
    base: str = "tandepth"
