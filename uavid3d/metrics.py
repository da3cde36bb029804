"""The benchmark's metric set (``docs/protocol.md``, ``docs/conventions.md``), and the protocol's
resize of a prediction to the GT size (:func:`resize_prediction`, the one resize that
``uavid3d evaluate`` and ``uavid3d predict`` share). numpy, and OpenCV for the resize.

Per frame, on valid GT pixels (finite, > 0) inside ``[min_depth, max_depth]`` and inside the
optional mask:

* ``abs_rel``  = mean(|D - D*| / D*)
* ``sq_rel``   = mean((D - D*)^2 / D*)          (divides by D*, not D*^2, as monodepth2)
* ``rmse``     = sqrt(mean((D - D*)^2))
* ``log_rmse`` = sqrt(mean(ln(D / D*)^2))       (natural log, computed as log of the ratio)
* ``delta{T}`` = mean(max(D/D*, D*/D) < 1.25^T), T = 1, 2, 3 (strict <)
* ``fine_delta{T}`` the same with 1.025^T (the paper's fine thresholds)

``aggregate`` is the plain mean over frames (the paper's per-scene number).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["METRIC_KEYS", "LOWER_IS_BETTER", "compute_metrics", "FrameScorer", "ValidGT", "aggregate",
           "valid_gt", "valid_mask", "resize_prediction"]  # fmt: skip

METRIC_KEYS = (
    "abs_rel",
    "sq_rel",
    "rmse",
    "log_rmse",
    "delta1",
    "delta2",
    "delta3",
    "fine_delta1",
    "fine_delta2",
    "fine_delta3",
)
LOWER_IS_BETTER = frozenset({"abs_rel", "sq_rel", "rmse", "log_rmse"})


def resize_prediction(pred: np.ndarray, shape) -> np.ndarray:
    """Bilinear resize to (H, W) (``cv2.INTER_LINEAR``, pixel centres aligned): the protocol's
    first step, and how ``uavid3d predict`` brings a model's output to the frame size. A no-op
    at the right size."""
    import cv2

    H, W = shape
    if pred.shape == (H, W):
        return pred
    return cv2.resize(pred, (W, H), interpolation=cv2.INTER_LINEAR)


def valid_mask(gt, *, min_depth: float, max_depth: float, mask=None) -> np.ndarray:
    """Pixels that count: finite GT > 0 inside [min_depth, max_depth] (and ``mask``)."""
    g = np.asarray(gt)
    with np.errstate(invalid="ignore"):
        m = np.isfinite(g) & (g > 0) & (g >= min_depth) & (g <= max_depth)
    if mask is not None:
        mk = np.asarray(mask)
        if mk.shape != g.shape:
            raise ValueError(f"mask shape {mk.shape} does not match GT shape {g.shape}")
        m &= mk.astype(bool)
    return m


def compute_metrics(pred, gt, *, min_depth: float, max_depth: float, mask=None) -> dict:
    """Metrics of a metric depth prediction against GT (both z-depth in metres, same shape).

    Raises ``ValueError`` when the shapes differ, when no GT pixel is valid, or when a
    prediction at a valid pixel is not a finite positive depth (clamp predictions first, as
    the benchmark protocol does).
    """
    p, g = np.asarray(pred), np.asarray(gt)
    if p.shape != g.shape:
        raise ValueError(f"prediction shape {p.shape} does not match GT shape {g.shape}")
    return FrameScorer(g, min_depth=min_depth, max_depth=max_depth, mask=mask)(p)


@dataclass(frozen=True)
class ValidGT:
    """A GT frame's valid pixels (:func:`valid_mask`): flat indices in C order and their GT
    values in float64, found once per frame for the scorer and the ``reference-*`` methods."""

    shape: tuple
    idx: np.ndarray
    g: np.ndarray

    @property
    def n(self) -> int:
        return int(self.idx.size)


def valid_gt(gt, *, min_depth: float, max_depth: float, mask=None) -> ValidGT:
    """:class:`ValidGT` of ``gt`` (the pixels and values ``gt[valid_mask(...)]`` selects)."""
    g = np.asarray(gt, dtype=np.float64)
    idx = np.flatnonzero(valid_mask(g, min_depth=min_depth, max_depth=max_depth, mask=mask))
    return ValidGT(g.shape, idx, g.reshape(-1)[idx])


class FrameScorer:
    """:func:`compute_metrics` of one GT frame for many predictions: the valid pixels and their
    GT values are found once, at the first score (the evaluation scores every frame with every
    method; the mask and the float64 copies of whole frames were half the cost of a score, and
    a frame no method scales is never scored), or given (:meth:`of`). Same arithmetic on the
    same values as :func:`compute_metrics`, so the same figures to the bit."""

    def __init__(self, gt, *, min_depth: float, max_depth: float, mask=None):
        if not (0 <= min_depth < max_depth):
            raise ValueError(f"need 0 <= min_depth < max_depth, got {min_depth}, {max_depth}")
        self._args = (gt, min_depth, max_depth, mask)
        self.valid: ValidGT | None = None
        self._work = None

    @classmethod
    def of(cls, valid: ValidGT) -> FrameScorer:
        """A scorer of the frame whose valid pixels are ``valid``."""
        self = cls.__new__(cls)
        self._args, self._work = None, None
        self._set(valid, "the depth range")
        return self

    def _set(self, valid: ValidGT, where: str) -> None:
        if valid.n == 0:
            raise ValueError(f"no valid GT pixel in {where}: the frame cannot be scored")
        self.valid = valid

    def __call__(self, pred, *, clip: tuple[float, float] | None = None) -> dict:
        """Metrics of ``pred`` (``clip``: clamped to (lo, hi) first, in its own dtype, as
        ``np.clip`` of the whole frame would)."""
        if self.valid is None:
            gt, lo, hi, mask = self._args
            self._set(valid_gt(gt, min_depth=lo, max_depth=hi, mask=mask), f"[{lo}, {hi}] m")
        v = self.valid
        p = np.asarray(pred)
        if p.shape != v.shape:
            raise ValueError(f"prediction shape {p.shape} does not match GT shape {v.shape}")
        if self._work is None:
            # Work arrays for every score of this frame. NumPy's frame-sized temporaries are
            # fresh pages each time (glibc gives large blocks back to the system on free): a
            # page fault per 4 KiB was half the cost of a score, and a boolean-mask gather
            # costs 6x a gather by index into an existing array.
            self._work = _Work(v.n)
        w = self._work
        p = w.gather(p, v.idx)  # our own copy of the valid pixels, in the prediction's dtype
        if clip is not None:
            np.clip(p, clip[0], clip[1], out=p)
        if p.dtype != np.float64:
            np.copyto(w.p, p)  # exact: every float32 is a float64
            p = w.p
        return _metrics(p, v.g, v.n, w)


class _Work:
    """The float64 and boolean work arrays of :func:`_metrics` for ``n`` pixels: separate
    arrays, not rows of one, so each starts where a fresh array would and reductions see the
    alignment they saw before."""

    def __init__(self, n: int):
        self.p, self.diff, self.ratio, self.log2, self.thresh, self.sq = (np.empty(n) for _ in range(6))
        self.test = np.empty(n, bool)
        self._own: dict = {}  # dtype -> gather buffer (float64 gathers into ``p``)

    def gather(self, pred: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """``pred.ravel()[idx]`` into this frame's buffer of ``pred``'s dtype."""
        dt = pred.dtype
        buf = self.p if dt == np.float64 else self._own.get(dt)
        if buf is None:
            buf = self._own[dt] = np.empty(idx.size, dt)
        return np.take(pred.reshape(-1), idx, out=buf, mode="clip")  # idx is in range: no clip


def _metrics(p: np.ndarray, g: np.ndarray, n: int, w: _Work | None = None) -> dict:
    # The textbook formulas (tests/test_metrics_align.py holds them) computed into work arrays
    # (``w``, reused across the scores of a frame): the same values to the bit (elementwise
    # operations do not depend on where they write; a mean of booleans is the count over n).
    w = w if w is not None else _Work(n)
    if not (np.isfinite(p, out=w.test).all() and np.greater(p, 0, out=w.test).all()):
        raise ValueError("prediction has non-finite or non-positive depth at valid GT pixels")
    diff = np.subtract(p, g, out=w.diff)
    ratio = np.divide(p, g, out=w.ratio)
    log2 = np.log(ratio, out=w.log2)
    log2 *= log2
    thresh = np.divide(1.0, ratio, out=w.thresh)
    np.maximum(ratio, thresh, out=thresh)  # max(p/g, g/p)
    sq = np.multiply(diff, diff, out=w.sq)
    np.abs(diff, out=diff)
    diff /= g
    out = {
        "abs_rel": float(np.mean(diff)),
        "sq_rel": float(np.mean(np.divide(sq, g, out=ratio))),
        "rmse": float(np.sqrt(np.mean(sq))),
        "log_rmse": float(np.sqrt(np.mean(log2))),
    }
    for T in (1, 2, 3):
        out[f"delta{T}"] = np.count_nonzero(np.less(thresh, 1.25**T, out=w.test)) / n
    for T in (1, 2, 3):
        out[f"fine_delta{T}"] = np.count_nonzero(np.less(thresh, 1.025**T, out=w.test)) / n
    out["n_pixels"] = n
    return out


def aggregate(per_frame: Iterable[Mapping]) -> dict:
    """Mean over frames of each metric key (frames weigh equally, as in the paper)."""
    rows = list(per_frame)
    if not rows:
        raise ValueError("no frames to aggregate")
    out = {k: float(np.mean([r[k] for r in rows])) for k in METRIC_KEYS}
    out["n_frames"] = len(rows)
    return out
