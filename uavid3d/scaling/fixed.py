"""``fixed``: one (s, t) for every frame, calibrated once on validation data (the paper's
"Fixed", calibrated on UAVid Germany val). Refuses to run without a calibration file."""

from __future__ import annotations

from dataclasses import dataclass

from .base import (
    Calibration,
    Frame,
    Method,
    ScaleResult,
    aligned_to_depth,
    frame_disparity,
    load_calibration,
    register_method,
)


@register_method
@dataclass
class Fixed(Method):
    """``depth = 1 / (s_fixed * rel + t_fixed)``; ``calibration``: calib.json path or dict."""

    name = "fixed"
    needs_calibration = True
    calibration: object = None

    def __post_init__(self):
        self.calibration: Calibration = load_calibration(self.calibration)

    def recover(self, rel, frame: Frame) -> ScaleResult:
        x = frame_disparity(rel, frame)
        s, t = self.calibration.scale, self.calibration.shift
        return ScaleResult(aligned_to_depth(s * x + t, frame.depth_range[1]), s, t, 0,
                           method=self.name)  # fmt: skip
