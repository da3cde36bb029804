"""Scale (and shift) alignment of relative predictions.

* :func:`median_scale`: the monodepth2 procedure in depth space, ``s = median(D*) / median(D)``.
* :func:`lsq_scale_shift`: closed-form least squares of the paper's Eq. 4,
  ``argmin_{s,t} sum (s * x_i + t - y_i)^2``, in float64 (use it in disparity space for
  scale- and shift-invariant models).
* :func:`robust_scale_shift`: the same fit by iteratively reweighted least squares with a
  Huber or Tukey loss (scale of the residuals from their median absolute value), for anchors with outliers.

All take an optional boolean mask and ignore non-finite values.
"""

from __future__ import annotations

import numpy as np

__all__ = ["median_scale", "lsq_scale_shift", "robust_scale_shift", "lsq_pairs", "robust_pairs",
           "DegenerateFitError"]


class DegenerateFitError(ValueError):
    """The alignment system has no unique solution (too few points or constant input)."""


def _pairs(x, y, mask):
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape:
        raise ValueError(f"shapes differ: {x.shape} vs {y.shape}")
    m = np.isfinite(x) & np.isfinite(y)
    if mask is not None:
        mk = np.asarray(mask, dtype=bool)
        if mk.shape != x.shape:
            raise ValueError(f"mask shape {mk.shape} does not match {x.shape}")
        m &= mk
    return x[m], y[m]


def median_scale(pred_depth, gt_depth, mask=None) -> float:
    """``median(gt) / median(pred)`` over pixels where both are finite and > 0 (and mask)."""
    p, g = _pairs(pred_depth, gt_depth, mask)
    keep = (p > 0) & (g > 0)
    if not np.any(keep):
        raise DegenerateFitError("median scaling needs at least one pixel with pred > 0, gt > 0")
    return float(np.median(g[keep]) / np.median(p[keep]))


def _solve(x, y, w=None):
    """Weighted closed form of min sum w (s x + t - y)^2 (normal equations, centred).
    ``w=None``: unit weights, without multiplying by them (1.0 * v == v and a sum of n ones is
    n exactly, so the result is bit-identical to ``w = ones``)."""
    if w is None:
        sw = float(x.size)
        mx, my = x.sum() / sw, y.sum() / sw
    else:
        sw = w.sum()
        if sw <= 0:
            raise DegenerateFitError("all weights are zero")
        mx, my = (w * x).sum() / sw, (w * y).sum() / sw
    dx, dy = x - mx, y - my
    wdx = dx if w is None else w * dx
    sxx = (wdx * dx).sum()
    # Degenerate when x is (numerically) constant: s is then undetermined.
    if sxx <= 1e-12 * max(sw * mx * mx, 1e-300) or sxx == 0:
        raise DegenerateFitError("x is constant over the selected points: scale is undetermined")
    s = (wdx * dy).sum() / sxx
    return float(s), float(my - s * mx)


def lsq_scale_shift(pred, target, mask=None) -> tuple[float, float]:
    """Least-squares ``(s, t)`` with ``s * pred + t ~ target`` (paper Eq. 4), float64.

    Raises :class:`DegenerateFitError` with fewer than 2 points or a constant ``pred``.
    """
    return lsq_pairs(*_pairs(pred, target, mask))


def lsq_pairs(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """:func:`lsq_scale_shift` on pairs already selected: 1D float64, finite (what
    ``_pairs`` gives), for callers that selected them anyway."""
    if x.size < 2:
        raise DegenerateFitError(f"least squares needs at least 2 points, got {x.size}")
    return _solve(x, y)


def robust_scale_shift(
    pred, target, mask=None, *, loss: str = "huber", c: float | None = None, iters: int = 20
) -> tuple[float, float]:
    """IRLS fit of ``s * pred + t ~ target`` with a Huber or Tukey (biweight) loss.

    ``c`` is the tuning constant in units of the robust residual scale (1.4826 * MAD); defaults
    1.345 (Huber) and 4.685 (Tukey), the 95 %-efficiency values. Starts from the least-squares
    solution; stops when (s, t) change by less than 1e-10 relative.
    """
    return robust_pairs(*_pairs(pred, target, mask), loss=loss, c=c, iters=iters)


def robust_pairs(x: np.ndarray, y: np.ndarray, *, loss: str = "huber", c: float | None = None,
                 iters: int = 20) -> tuple[float, float]:  # fmt: skip
    """:func:`robust_scale_shift` on pairs already selected (as :func:`lsq_pairs`)."""
    if x.size < 2:
        raise DegenerateFitError(f"robust fit needs at least 2 points, got {x.size}")
    if loss not in ("huber", "tukey"):
        raise ValueError(f"loss must be 'huber' or 'tukey', got {loss!r}")
    c = c if c is not None else (1.345 if loss == "huber" else 4.685)
    s, t = _solve(x, y)
    for _ in range(iters):
        r = y - (s * x + t)
        # MAD about zero, not about the median: a biased start would otherwise give every
        # point a residual far beyond the scale and zero Tukey weight.
        scale = 1.4826 * np.median(np.abs(r))
        if scale <= 1e-15 * max(np.abs(y).max(), 1e-300):
            break  # (near) exact fit
        u = np.abs(r) / (c * scale)
        if loss == "huber":
            w = np.where(u <= 1, 1.0, 1.0 / np.maximum(u, 1e-300))
        else:
            w = np.where(u < 1, (1 - u * u) ** 2, 0.0)
        if np.count_nonzero(w) < 2:
            break  # nothing left to fit: keep the last solution
        s_new, t_new = _solve(x, y, w)
        done = abs(s_new - s) <= 1e-10 * abs(s) + 1e-300 and abs(t_new - t) <= 1e-10 * (
            abs(t) + abs(s) * np.abs(x).mean()
        )
        s, t = s_new, t_new
        if done:
            break
    return s, t
