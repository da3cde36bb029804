"""Metrics against hand-computed values and properties; alignment against numpy lstsq."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from uavid3d.align import DegenerateFitError, lsq_scale_shift, median_scale, robust_scale_shift
from uavid3d.metrics import METRIC_KEYS, aggregate, compute_metrics


def test_hand_computed_values():
    gt = np.array([[50.0, 100.0], [40.0, 0.0]])  # 0 = invalid
    pred = np.array([[55.0, 90.0], [40.0, 7.0]])
    m = compute_metrics(pred, gt, min_depth=30, max_depth=150)
    # valid: (55 vs 50), (90 vs 100), (40 vs 40)
    assert m["n_pixels"] == 3
    assert m["abs_rel"] == pytest.approx((5 / 50 + 10 / 100 + 0) / 3)
    assert m["sq_rel"] == pytest.approx((25 / 50 + 100 / 100 + 0) / 3)
    assert m["rmse"] == pytest.approx(np.sqrt((25 + 100 + 0) / 3))
    assert m["log_rmse"] == pytest.approx(np.sqrt((np.log(1.1) ** 2 + np.log(0.9) ** 2) / 3))
    # ratios max(p/g, g/p): 1.1, 1.111.., 1.0
    assert m["delta1"] == 1.0
    assert m["fine_delta1"] == pytest.approx(1 / 3)  # only 1.0 < 1.025
    assert m["fine_delta2"] == pytest.approx(1 / 3)  # 1.025^2 = 1.0506
    assert m["fine_delta3"] == pytest.approx(1 / 3)  # 1.025^3 = 1.0769
    assert m["delta2"] == m["delta3"] == 1.0


def test_strict_threshold():
    gt = np.array([100.0, 100.0])
    pred = np.array([125.0, 124.999])
    m = compute_metrics(pred, gt, min_depth=1, max_depth=200)
    assert m["delta1"] == 0.5  # ratio exactly 1.25 does not count (strict <)


def test_range_mask_and_errors():
    gt = np.array([10.0, 50.0, 200.0])
    pred = np.array([1.0, 50.0, 1.0])
    m = compute_metrics(pred, gt, min_depth=30, max_depth=150)
    assert m["abs_rel"] == 0 and m["n_pixels"] == 1
    with pytest.raises(ValueError, match="no valid GT"):
        compute_metrics(pred, np.zeros(3), min_depth=30, max_depth=150)
    with pytest.raises(ValueError, match="shape"):
        compute_metrics(pred[:2], gt, min_depth=30, max_depth=150)


depth_arrays = arrays(np.float64, st.integers(5, 60), elements=st.floats(31, 149))


@settings(max_examples=60, deadline=None)
@given(gt=depth_arrays, noise=st.floats(0.7, 1.4), k=st.integers(-6, 6), seed=st.integers(0, 99))
def test_joint_power_of_two_scaling_invariance(gt, noise, k, seed):
    """Scaling prediction and GT (and the range) by 2^k leaves abs_rel and the deltas
    unchanged (powers of two are exact in floating point)."""
    rng = np.random.default_rng(seed)
    pred = gt * rng.uniform(noise, 1 / noise if noise < 1 else noise, gt.shape)
    a = compute_metrics(pred, gt, min_depth=30, max_depth=150)
    s = 2.0**k
    b = compute_metrics(pred * s, gt * s, min_depth=30 * s, max_depth=150 * s)
    for key in ("abs_rel", "delta1", "delta2", "delta3", "fine_delta1", "fine_delta2",
                "fine_delta3", "log_rmse"):  # fmt: skip
        assert a[key] == pytest.approx(b[key], rel=1e-12, abs=1e-15)
    assert b["rmse"] == pytest.approx(a["rmse"] * s)


@settings(max_examples=60, deadline=None)
@given(gt=depth_arrays, data=st.data())
def test_masked_pixels_do_not_matter(gt, data):
    n = gt.size
    mask = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    assume(mask.any())
    pred = gt * 1.07
    junk = data.draw(st.sampled_from([np.nan, np.inf, -5.0, 0.0, 1e9]))
    pred2 = np.where(mask, pred, junk)
    gt2 = np.where(mask, gt, data.draw(st.sampled_from([np.nan, 77.0, 0.0])))
    a = compute_metrics(pred[mask], gt[mask], min_depth=30, max_depth=150)
    b = compute_metrics(pred2, gt2, min_depth=30, max_depth=150, mask=mask)
    for key in METRIC_KEYS:
        assert a[key] == pytest.approx(b[key], rel=1e-12)


def test_aggregate_is_mean_over_frames():
    gt = np.full(10, 100.0)
    rows = [compute_metrics(gt * f, gt, min_depth=30, max_depth=150) for f in (1.1, 1.3)]
    agg = aggregate(rows)
    assert agg["abs_rel"] == pytest.approx(0.2)
    assert agg["delta1"] == pytest.approx(0.5)
    assert agg["n_frames"] == 2
    with pytest.raises(ValueError):
        aggregate([])


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 300), seed=st.integers(0, 10**6))
def test_lsq_matches_numpy_lstsq(n, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 1, n) * rng.uniform(0.01, 100)
    assume(np.ptp(x) > 1e-6 * max(1.0, np.abs(x).max()))
    y = rng.uniform(-3, 3) * x + rng.uniform(-5, 5) + rng.normal(0, 0.3, n)
    s, t = lsq_scale_shift(x, y)
    ref, *_ = np.linalg.lstsq(np.c_[x, np.ones(n)], y, rcond=None)
    np.testing.assert_allclose([s, t], ref, rtol=1e-7, atol=1e-9)


def test_lsq_mask_and_degenerate():
    x = np.array([1.0, 2.0, 3.0, np.nan, 100.0])
    y = 2 * x + 1
    y[-1] = -1000
    s, t = lsq_scale_shift(x, y, mask=[True, True, True, True, False])
    assert (s, t) == pytest.approx((2.0, 1.0))
    with pytest.raises(DegenerateFitError, match="constant"):
        lsq_scale_shift(np.ones(10), np.arange(10.0))
    with pytest.raises(DegenerateFitError, match="at least 2"):
        lsq_scale_shift(np.array([1.0]), np.array([2.0]))


def test_median_scale():
    gt = np.array([10.0, 20, 30, 0])
    assert median_scale(gt / 4, gt) == pytest.approx(4.0)


@pytest.mark.parametrize("loss", ["huber", "tukey"])
def test_robust_fit_ignores_outliers(loss):
    rng = np.random.default_rng(3)
    x = rng.uniform(0.005, 0.03, 400)
    y = 0.8 * x + 0.002 + rng.normal(0, 1e-5, 400)
    y[:60] = rng.uniform(0.2, 0.5, 60) * x[:60]  # 15 % gross outliers (e.g. non-ground)
    s_ls, _ = lsq_scale_shift(x, y)
    s, t = robust_scale_shift(x, y, loss=loss)
    assert abs(s - 0.8) < 0.02 < abs(s_ls - 0.8)
    assert t == pytest.approx(0.002, abs=3e-4)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), dtypes=st.lists(st.sampled_from([np.float16, np.float32, np.float64]),
                                                      min_size=1, max_size=4),
       lo=st.floats(0.5, 40.0), span=st.floats(0.1, 120.0), transposed=st.booleans())  # fmt: skip
def test_frame_scorer_equals_compute_metrics_on_the_clamped_frame(seed, dtypes, lo, span, transposed):
    """The evaluation scores a frame's methods with one FrameScorer (its work arrays reused from
    score to score, whatever the predictions' dtypes and layouts): the same figures, to the bit,
    as compute_metrics on the whole clamped frame and as the textbook formulas (bounds not
    representable in float32 included: the clamp happens in the prediction's own dtype)."""
    from uavid3d.metrics import FrameScorer

    rng = np.random.default_rng(seed)
    hi = lo + span
    gt = rng.uniform(0, hi * 1.3, (24, 40))
    gt[rng.random(gt.shape) < 0.2] = 0  # no label
    gt[0, 0] = (lo + hi) / 2  # at least one valid pixel
    if transposed:  # a non-contiguous GT and predictions
        gt = np.ascontiguousarray(gt.T).T
    valid = (gt > 0) & (gt >= lo) & (gt <= hi)
    scorer = FrameScorer(gt, min_depth=lo, max_depth=hi)
    for dtype in dtypes * 2:
        pred = (gt * rng.uniform(0.5, 1.6) + rng.normal(0, 2, gt.shape)).astype(dtype)
        pred = np.ascontiguousarray(pred.T).T if transposed else pred
        clamped = np.clip(pred, lo, hi)
        want = compute_metrics(clamped, gt, min_depth=lo, max_depth=hi)
        got = scorer(pred, clip=(lo, hi))
        assert got == want
        assert {k: got[k] for k in METRIC_KEYS} == _textbook(clamped[valid].astype(np.float64), gt[valid])


def _textbook(p, g):
    """The metrics written plainly (what uavid3d.metrics computes with fewer temporaries)."""
    diff, ratio = p - g, p / g
    thresh = np.maximum(ratio, 1.0 / ratio)
    out = {"abs_rel": float(np.mean(np.abs(diff) / g)), "sq_rel": float(np.mean(diff**2 / g)),
           "rmse": float(np.sqrt(np.mean(diff**2))), "log_rmse": float(np.sqrt(np.mean(np.log(ratio) ** 2)))}
    out.update({f"delta{T}": float(np.mean(thresh < 1.25**T)) for T in (1, 2, 3)})
    out.update({f"fine_delta{T}": float(np.mean(thresh < 1.025**T)) for T in (1, 2, 3)})
    return out


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 5000), spread=st.floats(0.0, 0.6))
def test_metrics_equal_the_textbook_formulas_to_the_bit(seed, n, spread):
    rng = np.random.default_rng(seed)
    g = rng.uniform(1.0, 200.0, n)
    p = g * np.exp(rng.normal(0, spread, n))
    p[: n // 7] = g[: n // 7] * 1.025  # on a threshold
    m = compute_metrics(p, g, min_depth=0.5, max_depth=250.0)
    want = _textbook(p, g)
    assert {k: m[k] for k in want} == want and m["n_pixels"] == n
