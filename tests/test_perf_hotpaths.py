"""`uavid3d perf dense`, `fusion` and `evaluation` at small sizes, one timed run each: the
figures are consistent with each other (ratio = baseline / candidate), the baselines compute
what the candidates compute (bit-identical depth, identical evaluation rows), and the accuracy
figures agree with the exact depth of the ray-cast toy city. Speeds are not asserted here."""

from __future__ import annotations

import numpy as np
import pytest

SIZE = (128, 256)
FRAMES = 7


def _ratio_ok(fig: dict, baseline: str, candidate: str, unit: float, key: str = "ratio") -> bool:
    """``fig[key]`` (rounded to 0.01) is baseline / candidate of the figures (rounded to
    ``unit``), up to those roundings."""
    b, c = fig[baseline], fig[candidate]
    assert b > 0 and c > 0
    return abs(fig[key] - b / c) <= 0.005 + (b / c) * (unit / 2) * (1 / b + 1 / c) + 1e-9


def test_dense_reference_sweep_is_the_sweep_and_its_accuracy_is_the_exact_depths():
    from uavid3d.mvs.planesweep import sweep_view
    from uavid3d.perf.mvs import _dense_case, bench_dense, reference_sweep

    fig = bench_dense(1, size=SIZE, n_frames=FRAMES)
    assert fig["image"] == f"{SIZE[0]}x{SIZE[1]}" and fig["sources"] == 4
    assert fig["identical_to_baseline"] is True
    assert _ratio_ok(fig, "reference_sweep_ms", "sweep_ms", 0.1)
    assert _ratio_ok(fig, "reference_sweep_cpu_ms", "sweep_cpu_ms", 0.1, "cpu_ratio")
    # The accuracy figure, recomputed here in plain numpy from the ray-cast depth.
    ref, srcs, rng, p, gt = _dense_case(SIZE, FRAMES, 0)
    depth, score = sweep_view(ref, srcs, rng, p)
    inside = (gt >= 30.0) & (gt <= 150.0)
    have = inside & (depth > 0)
    abs_rel = float(np.mean(np.abs(depth[have] - gt[have]) / gt[have]))
    assert fig["abs_rel"] == pytest.approx(abs_rel, abs=1e-5)
    assert fig["coverage"] == pytest.approx(have.sum() / inside.sum(), abs=1e-4)
    assert abs_rel < 0.02 and fig["coverage"] > 0.5, fig
    # The baseline follows the parameters like the sweep does (not a copy of one output).
    p.best_k = 1
    d1, _ = reference_sweep(ref, srcs, rng, p)
    np.testing.assert_array_equal(d1, sweep_view(ref, srcs, rng, p)[0])
    assert not np.array_equal(d1, depth)


def test_fusion_upsample_figures_against_the_exact_depth():
    from uavid3d.perf.mvs import bench_fusion

    fig = bench_fusion(1, size=SIZE, n_frames=5)
    assert fig["frames"] == 5 and fig["image"] == f"{SIZE[0]}x{SIZE[1]}"
    assert _ratio_ok(fig, "upsample2_ms_per_frame", "upsample1_ms_per_frame", 0.1)
    p1, p2 = fig["upsample1_points_per_frame"], fig["upsample2_points_per_frame"]
    # At most one point per depth-map pixel: 2x maps have 4x the pixels.
    assert p1 <= SIZE[0] * SIZE[1] and 2.5 * p1 < p2 <= 4 * SIZE[0] * SIZE[1]
    # Exact maps: the cloud lies on the surface, and the denser one labels more pixels.
    for k in ("upsample1", "upsample2"):
        assert fig[f"{k}_label_abs_rel"] < 0.01 and fig[f"{k}_label_coverage"] > 0.6, fig
    assert fig["upsample2_label_coverage"] > fig["upsample1_label_coverage"]


def test_evaluation_issue_and_now_share_identical_rows(tiny_world):
    from uavid3d.demo import DEMO_METHODS
    from uavid3d.perf.evaluation import ISSUE_METHODS, bench_evaluation

    fig = bench_evaluation(1, preset="tiny", world=tiny_world, workers=2)
    shared = [m for m in ISSUE_METHODS if m in DEMO_METHODS]
    assert fig["shared_methods"] == shared and fig["now_methods"] == list(DEMO_METHODS)
    assert fig["scene"] == "tiny-b" and fig["frames"] > 0
    assert fig["shared_rows"] == fig["frames"] * len(shared)
    assert fig["identical_rows"] is True
    assert fig["issue_workers"] == 1 and fig["now_workers"] == 2 and "multi-process" in fig["cores"]
    assert _ratio_ok(fig, "issue_s_per_frame", "now_s_per_frame", 0.001)
    assert set(fig["issue_method_ms"]) == set(ISSUE_METHODS)


def test_compare_rows_sees_a_changed_value_and_ignores_only_the_time():
    from uavid3d.perf.evaluation import compare_rows

    a = [{"frame_id": "f0", "method": "fixed", "abs_rel": "0.1", "ms": "3.0"},
         {"frame_id": "f0", "method": "camera-height", "abs_rel": "0.2", "ms": "900"}]  # fmt: skip
    b = [{**a[0], "ms": "1.0"}]
    assert compare_rows(a, b, ["fixed"]) == (True, 1)
    assert compare_rows(a, [{**b[0], "abs_rel": "0.10001"}], ["fixed"]) == (False, 1)
    assert compare_rows(a, b, ["fixed", "camera-height"])[0] is False


def test_matching_benchmark_times_both_matchers_on_the_same_pairs():
    """`uavid3d perf matching` at a small size: every pair matched by both, the exact one the
    same in every run, and the ratio the ratio of the figures."""
    from uavid3d.perf.matching import bench_matching

    fig = bench_matching(2, n_images=3, size=(192, 256), max_features=2048)
    assert fig["pairs"] == 3 and fig["runs"] == 2 and len(fig["features_per_image"]) == 3
    assert min(fig["features_per_image"]) > 300  # real SIFT work, not empty images
    assert fig["exact_pairs_differing_between_runs"] == 0
    assert fig["exact_matches"] > 100 and fig["pycolmap_matches"] > 100
    # the same rule: the approximate index finds about as many (never an order more)
    assert 0.8 < fig["pycolmap_matches"] / fig["exact_matches"] < 1.2
    assert _ratio_ok(fig, "pycolmap_cpu_ms_per_pair", "exact_cpu_ms_per_pair", 0.1)
