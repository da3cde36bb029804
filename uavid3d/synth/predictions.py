"""Simulated relative depth models: per-frame relative *disparity* with a seeded error model that
behaves like a real model (``docs/conventions.md``).

Error model, applied to the exact z-depth ``D*`` of a frame (in log depth ``L = ln D``, then in
disparity), every term seeded by (seed, model, sequence[, frame]):

1. **sky**: pixels without GT get a far depth (3 x the frame's largest depth), as models do.
2. **depth-dependent bias**: ``L <- L_ref + gamma (L - L_ref)`` (``gamma < 1`` compresses the
   depth range, far things come out too near), ``L_ref`` = the frame's median.
3. **smooth low-frequency warp**: a Gaussian random field of correlation length
   ``warp_scale`` x image width and std ``warp_sigma``, which drifts slowly over the frames of a
   sequence (``warp_temporal``), plus a per-sequence vertical tilt (``tilt_sigma``): the kind of
   error a least-squares scale/shift cannot remove.
4. **vegetation**: tree and bush relief is flattened toward the surrounding depth
   (``veg_flatten``) and gets correlated noise (``veg_noise``).
5. **water**: biased (``water_bias``, farther, as reflections suggest) and noisy.
6. **noise**: correlated pixel noise of std ``noise_sigma``.
7. **blur at depth discontinuities**: a Gaussian blur of the disparity (``edge_blur_px``).
8. **output**: ``ssi`` normalises with the paper's Eq. 1-2 (``(d - median(d)) / mean|d -
   median(d)|``, MiDaS / Depth Anything); ``scale`` multiplies the disparity by a per-frame scale
   that drifts as a random walk (``scale_drift``), as a self-supervised model's does. Resized to
   ``resolution`` x the GT size (area interpolation) where that is not 1.

Presets: ``da-like`` (strong foundation model; reference least squares on ``flat-urban`` gives an
AbsRel of about 0.027, the paper's 0.027) and ``ssl-like`` (weaker, self-supervised-like, scale drift, half
resolution).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from . import materials as M
from .rng import stream

__all__ = ["PredictionModel", "MODELS", "SequencePredictor", "reference_lsq_metrics", "model_card"]


@dataclass(frozen=True)
class PredictionModel:
    name: str
    output: str  # "ssi" (Eq. 1-2) or "scale"
    gamma: float = 0.95
    warp_sigma: float = 0.02
    warp_scale: float = 0.35
    warp_temporal: float = 0.08
    tilt_sigma: float = 0.02
    veg_flatten: float = 0.5
    veg_noise: float = 0.03
    water_bias: float = 0.12
    water_noise: float = 0.06
    noise_sigma: float = 0.006
    edge_blur_px: float = 1.2
    scale_drift: float = 0.0
    base_scale: float = 1.0
    resolution: float = 1.0
    description: str = ""


MODELS: dict[str, PredictionModel] = {
    "da-like": PredictionModel(
        "da-like", "ssi", gamma=0.93, warp_sigma=0.032, warp_scale=0.35, warp_temporal=0.08,
        tilt_sigma=0.02, veg_flatten=0.6, veg_noise=0.05, water_bias=0.12, water_noise=0.06,
        noise_sigma=0.008, edge_blur_px=1.5,
        description="Depth Anything-like: relative disparity, scale- and shift-invariant (Eq. 1-2)",
    ),
    "ssl-like": PredictionModel(
        "ssl-like", "scale", gamma=0.84, warp_sigma=0.065, warp_scale=0.3, warp_temporal=0.15,
        tilt_sigma=0.05, veg_flatten=0.75, veg_noise=0.06, water_bias=0.2, water_noise=0.1,
        noise_sigma=0.015, edge_blur_px=2.5, scale_drift=0.06, base_scale=4.0, resolution=0.5,
        description="self-supervised-like: up-to-scale disparity whose scale drifts between frames",
    ),
}  # fmt: skip


def model_card(m: PredictionModel) -> dict:
    return {"name": m.name, "kind": "relative-disparity",
            "normalisation": "ssi-median-mad (paper Eq. 1-2)" if m.output == "ssi"
            else "none: positive disparity up to a per-frame scale",
            "resolution_factor": m.resolution, "error_model": asdict(m),
            "generator": "uavid3d.synth.predictions"}  # fmt: skip


def _random_field(rng, shape, corr_px):
    """Zero-mean unit-std Gaussian random field with a correlation length of ``corr_px``
    (white noise on a grid ~corr/4 coarser, blurred, upsampled: cheap at any length)."""
    H, W = shape
    f = max(corr_px / 4.0, 1.0)
    h, w = max(int(np.ceil(H / f)) + 4, 4), max(int(np.ceil(W / f)) + 4, 4)
    g = rng.standard_normal((h, w), dtype=np.float32)
    g = cv2.GaussianBlur(g, (0, 0), max(corr_px / f / 2.0, 0.5))
    if f > 1.0:
        g = cv2.resize(g, (int(w * f), int(h * f)), interpolation=cv2.INTER_LINEAR)
    g = g[:H, :W]
    g -= g.mean()
    return g / max(float(g.std()), 1e-9)


def _smooth(a, sigma):
    """A wide Gaussian blur, done at a quarter resolution (the result is smooth anyway)."""
    H, W = a.shape
    if sigma < 8 or min(H, W) < 64:
        return cv2.GaussianBlur(a, (0, 0), sigma)
    small = cv2.resize(a, (W // 4, H // 4), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma / 4)
    return cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)


class SequencePredictor:
    """Predictions of one model for the frames of one sequence (the slow terms - warp, tilt,
    scale drift - are per sequence)."""

    def __init__(self, model: PredictionModel, seed: int, sequence: str, shape, n_frames: int):
        self.m = model
        self.seed = seed
        self.seq = sequence
        H, W = shape
        rng = stream(seed, "pred", model.name, sequence)
        corr = model.warp_scale * W
        self.warp_a = _random_field(rng, (H, W), corr)
        self.warp_b = _random_field(rng, (H, W), corr)
        self.phase0 = rng.uniform(0, 2 * np.pi)
        self.tilt = rng.normal(0, model.tilt_sigma)
        steps = rng.normal(0, model.scale_drift, n_frames)
        self.log_scale = np.cumsum(steps) - steps[0]
        vv = (np.arange(H, dtype=np.float32) + 0.5) / H - 0.5
        self.ramp = np.repeat(vv[:, None], W, axis=1)
        # fine noise fields, drawn once per sequence; each frame takes a random window of them
        # (white noise per frame at full resolution would dominate the cost)
        self.pad = 64
        self.fine = _random_field(rng, (H + self.pad, W + self.pad), 1.5)
        self.vegf = _random_field(rng, (H + self.pad, W + self.pad), max(W / 200.0, 2.0))

    def _window(self, rng, field, shape):
        dy, dx = rng.integers(0, self.pad, 2)
        return field[dy : dy + shape[0], dx : dx + shape[1]]

    def predict(self, index: int, depth: np.ndarray, material: np.ndarray) -> np.ndarray:
        m = self.m
        H, W = depth.shape
        rng = stream(self.seed, "pred", m.name, self.seq, index)
        valid = depth > 0
        D = np.where(valid, depth, 0).astype(np.float32)
        far = 3.0 * float(D.max()) if np.any(valid) else 1000.0
        L = np.log(np.where(valid, D, far)).astype(np.float32)
        Lref = float(np.median(L[valid])) if np.any(valid) else float(np.log(far))
        L = Lref + m.gamma * (L - Lref)
        ph = self.phase0 + index * m.warp_temporal * np.pi / 2
        L += m.warp_sigma * (np.cos(ph) * self.warp_a + np.sin(ph) * self.warp_b)
        L += (self.tilt + rng.normal(0, m.tilt_sigma * 0.2)) * self.ramp
        veg = np.isin(material, (M.CANOPY, M.CONIFER, M.BUSH, M.TRUNK)).astype(np.float32)
        if veg.any():
            Ls = _smooth(L, max(W / 80.0, 2.0))
            vn = self._window(rng, self.vegf, (H, W))
            L += veg * (m.veg_flatten * (Ls - L) + m.veg_noise * vn)
        water = (material == M.WATER).astype(np.float32)
        if water.any():
            L += water * (m.water_bias + m.water_noise * _random_field(rng, (H, W), W / 40.0))
        L += m.noise_sigma * self._window(rng, self.fine, (H, W))
        d = np.exp(-L)
        if m.edge_blur_px > 0:
            d = cv2.GaussianBlur(d, (0, 0), m.edge_blur_px * W / 1024.0 + 0.3)
        if m.resolution != 1.0:
            h, w = max(int(round(H * m.resolution)), 8), max(int(round(W * m.resolution)), 8)
            d = cv2.resize(d, (w, h), interpolation=cv2.INTER_AREA)
        if m.output == "ssi":
            t = np.median(d)
            s = np.mean(np.abs(d - t))
            out = (d - t) / max(float(s), 1e-12)
        else:
            # a fixed network scale (disparity x 60 m) that drifts over the sequence
            out = d * np.float32(m.base_scale * 60.0 * np.exp(self.log_scale[index]))
        return out.astype(np.float32)


def reference_lsq_metrics(pred: np.ndarray, gt: np.ndarray, depth_range) -> dict:
    """The benchmark's *reference* scaling of one frame: resize the disparity to the GT
    (bilinear), least-squares scale/shift against the GT disparity on valid pixels in range
    (paper Eq. 4), clamp to the range, metrics. A reporting helper for the synthetic world."""
    from ..align import lsq_scale_shift
    from ..metrics import compute_metrics, valid_mask

    lo, hi = depth_range
    if pred.shape != gt.shape:
        pred = cv2.resize(pred, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_LINEAR)
    mask = valid_mask(gt, min_depth=lo, max_depth=hi)
    gd = np.zeros_like(gt, dtype=np.float64)
    gd[mask] = 1.0 / gt[mask]
    s, t = lsq_scale_shift(pred, gd, mask)
    disp = s * pred.astype(np.float64) + t
    with np.errstate(divide="ignore"):
        D = np.where(disp > 0, 1.0 / disp, hi)
    D = np.clip(D, lo, hi)
    return compute_metrics(D, gt, min_depth=lo, max_depth=hi)
