"""``camera-height``: the paper's adaptation of height-based scaling to scale- and
shift-invariant models (section "Adapting Camera Height Scaling"), made geometrically exact.

The flat-ground disparity ``h*`` comes from per-pixel ray/plane intersection in z-depth, using
pitch and roll from the pose and the AGL (:func:`uavid3d.ground.flat_ground_disparity`), where
the paper builds it per row from ``h / cos(alpha_r)``. Ground pixels are those with a normal
close to vertical *and* in the adapted-CSF ground mask (paper: normals, augmented by CSF); the
fit is least squares of the relative disparity against ``h*`` on them, restricted to the depth
range. When it cannot scale a frame it says why and uses its named fallback (``fixed``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..ground import (
    CSF_DETREND,
    CSF_FAST,
    CSFParams,
    GroundError,
    flat_ground_disparity,
    normals_ground_mask,
)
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
from .common import Fallback, FitError, as_csf_params, csf_mask, fit, in_range, semantic_mask


@register_method
@dataclass
class CameraHeight(Fallback, Method):
    """The paper's configuration: normals on every pixel (full resolution) and the adapted CSF
    at full resolution without detrending (the paper's CSFParams defaults), least squares of
    the relative disparity against ``h*``, fallback ``fixed``.

    Parameters: ``calibration`` (rough scaling of the CSF), ``csf`` (CSFParams, or a dict of
    overrides of ``csf_default``; its ``size`` is also where the normals are computed),
    ``use_csf``/``use_normals``, ``semantic`` (the frame's semantic Road + Low vegetation in
    place of CSF: Table III's semantic row), ``max_normal_angle`` (deg), ``min_pixels``,
    ``fallback``."""

    name = "camera-height"
    csf_default = CSFParams()  # a class attribute, not a parameter: the variants' differ
    needs_calibration = True
    calibration: object = None
    csf: object = None
    use_csf: bool = True
    use_normals: bool = True
    semantic: bool = False
    max_normal_angle: float = 25.0
    min_pixels: int = 50
    fallback: str | None = "fixed"

    def __post_init__(self):
        self.calibration = load_calibration(self.calibration)
        self.csf = as_csf_params(self.csf, self.csf_default)

    def ground(self, x, frame: Frame, agl: float) -> np.ndarray:
        """Ground pixels: normals (on the rough metric depth) and CSF, as configured."""
        cal = self.calibration
        m = np.isfinite(x)
        if self.semantic:
            m &= semantic_mask(frame, x.shape)
        elif self.use_csf:
            m &= csf_mask(x, frame, agl, cal, self.csf).mask
        if self.use_normals:
            rough = cal.scale * x + cal.shift
            kw = {"max_angle_deg": self.max_normal_angle, "size": self.csf.size}
            if self.csf.size is not None:  # normals on the downsampled rough disparity
                g = normals_ground_mask(None, frame.camera, frame.cam_from_world,
                                        disparity=rough, **kw)  # fmt: skip
            else:
                depth = np.where(rough > 0, 1.0 / np.where(rough > 0, rough, 1.0), 0.0)
                g = normals_ground_mask(depth, frame.camera, frame.cam_from_world, **kw)
            m &= g
        return m

    def recover(self, rel, frame: Frame) -> ScaleResult:
        x = frame_disparity(rel, frame)
        agl = frame_agl(frame)
        if not np.isfinite(agl):
            return self._fallback_result(rel, frame, "no AGL for the frame")
        hstar = flat_ground_disparity(frame.camera, frame.cam_from_world, agl)
        try:
            g = self.ground(x, frame, agl)
        except (GroundError, FitError) as e:
            return self._fallback_result(rel, frame, f"ground segmentation failed: {e}")
        # The anchors first, then the range test and the fit on them alone: the same values
        # in the same order as on the full arrays, without converting every pixel.
        g &= hstar > 0  # ground() returns a fresh mask
        idx = np.flatnonzero(g)
        xa, ha = np.ravel(x)[idx], hstar.ravel()[idx]
        try:
            s, t, n = fit(xa, ha, in_range(1.0 / ha, frame.depth_range), min_points=self.min_pixels)
        except FitError as e:
            return self._fallback_result(rel, frame, f"camera-height fit: {e}")
        return ScaleResult(aligned_to_depth(s * x + t, frame.depth_range[1]), s, t, n,
                           method=self.name, info={"agl": agl})  # fmt: skip


@register_method
@dataclass
class CameraHeightFast(CameraHeight):
    """``camera-height`` with CSF and the normals on the depth map downsampled to 64x128 (the
    paper's Discussion speed-up, applied to both; the normals' area average also smooths the
    prediction's pixel noise) and the masks brought back to full size, CSF's cost bounded
    (protocol 1.2, :data:`uavid3d.ground.CSF_FAST`: at most 6144 cloth nodes, 30 iterations):
    ~30-50 ms per 512x1024 frame on one core whatever the view and the prediction, where the
    paper's configuration takes 0.2-14 s. Synthetic Table I (docs/protocol.md): AbsRel within
    0.0007 of ``camera-height`` on flat-urban and hilly-mixed, hilly-lake a/b -0.081 / -0.007."""

    name = "camera-height-fast"
    csf_default = CSF_FAST


@register_method
@dataclass
class CameraHeightDetrend(CameraHeight):
    """``camera-height-fast`` plus the quadratic detrend before CSF (not in the paper):
    protocol 1.0's ``camera-height``, with the bounded CSF of 1.2. Synthetic Table I
    (docs/protocol.md): AbsRel within 0.0004 of ``camera-height`` on flat-urban and hilly-mixed,
    hilly-lake a/b -0.081 / -0.012 (0.274 / 0.200 instead of 0.355 / 0.211)."""

    name = "camera-height-detrend"
    csf_default = CSF_DETREND
