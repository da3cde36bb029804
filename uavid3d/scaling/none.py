"""``none``: a metric prediction scored as it is (the paper's ZoeDepth* row of Table I and the
UniDepth "None*" rows of Table IV). Only ``metric-depth`` predictions have a scale to keep; a
relative one is refused. A value that is not a positive finite depth becomes ``max_depth`` of
the frame's range, as the disparity policy does for aligned disparities (docs/protocol.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .base import Frame, Method, ScaleResult, register_method


@register_method
@dataclass
class NoScaling(Method):
    """``depth = prediction`` (metres); no parameters."""

    name = "none"

    def recover(self, rel, frame: Frame) -> ScaleResult:
        if frame.kind != "metric-depth":
            raise InputError(f"scaling 'none' scores metric-depth predictions only, not {frame.kind!r}")
        d = np.asarray(rel, np.float32)
        ok = np.isfinite(d) & (d > 0)
        depth = d if ok.all() else np.where(ok, d, np.float32(frame.depth_range[1]))
        return ScaleResult(depth.astype(np.float32, copy=False), 1.0, 0.0, 0,
                           method=self.name, space="depth")  # fmt: skip
