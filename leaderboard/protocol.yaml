# The benchmark protocol of `uavid3d submit evaluate` (docs/protocol.md). A submission's
# `scaling` names methods from `methods`; each runs with exactly the parameters below and a
# calibration the benchmark computes on the submission's own `calibration_split` predictions
# (never the submitter's). Metrics, depth range, resize, clamp and disparity policy are those of
# docs/protocol.md. Changing anything here (a method, a parameter, a split) changes `version`
# (1.1: `tandepth` and `camera-height` are the paper's configurations, full-resolution CSF
# without detrending; protocol 1.0's meanings are `tandepth-detrend` / `camera-height-detrend`.
# 1.2: the 64x128 variants' CSF has a bounded cost: cloth_budget, iterations, time_step).
version: '1.2'
document: docs/protocol.md
calibration_split: val
score_split: test
methods:
  none: {}
  reference-lsq: {}
  reference-median: {}
  fixed: {}
  # The paper's configurations (docs/protocol.md, "Scaling methods"); the variants beyond
  # the paper carry their own names.
  camera-height:
    csf: {cloth_resolution: 1.5, class_threshold: 0.5, rigidness: 1, time_step: 0.65,
      iterations: 500, slope_smooth: true, central_rows: 35, size: null, max_range_factor: 8.0,
      range_margin: 2.0, trim_quantile: 0.002, trim_pad: 0.05, max_cloth_nodes: 2000000,
      threads: 1, detrend: none, detrend_bin_m: 10.0, cloth_budget: null}
    use_csf: true
    use_normals: true
    semantic: false
    max_normal_angle: 25.0
    min_pixels: 50
    fallback: fixed
  camera-height-fast:
    csf:
      cloth_resolution: 1.5
      class_threshold: 0.5
      rigidness: 1
      time_step: 1.0
      iterations: 30
      slope_smooth: true
      central_rows: 35
      size: [64, 128]
      max_range_factor: 8.0
      range_margin: 2.0
      trim_quantile: 0.002
      trim_pad: 0.05
      max_cloth_nodes: 2000000
      threads: 1
      detrend: none
      detrend_bin_m: 10.0
      cloth_budget: 6144
    use_csf: true
    use_normals: true
    semantic: false
    max_normal_angle: 25.0
    min_pixels: 50
    fallback: fixed
  camera-height-detrend:
    csf:
      cloth_resolution: 1.5
      class_threshold: 0.5
      rigidness: 1
      time_step: 1.0
      iterations: 30
      slope_smooth: true
      central_rows: 35
      size: [64, 128]
      max_range_factor: 8.0
      range_margin: 2.0
      trim_quantile: 0.002
      trim_pad: 0.05
      max_cloth_nodes: 2000000
      threads: 1
      detrend: quadratic
      detrend_bin_m: 10.0
      cloth_budget: 6144
    use_csf: true
    use_normals: true
    semantic: false
    max_normal_angle: 25.0
    min_pixels: 50
    fallback: fixed
  tandepth:
    csf: {cloth_resolution: 1.5, class_threshold: 0.5, rigidness: 1, time_step: 0.65,
      iterations: 500, slope_smooth: true, central_rows: 35, size: null, max_range_factor: 8.0,
      range_margin: 2.0, trim_quantile: 0.002, trim_pad: 0.05, max_cloth_nodes: 2000000,
      threads: 1, detrend: none, detrend_bin_m: 10.0, cloth_budget: null}
    use_csf: true
    semantic: false
    min_anchors: 10
    window: [5, 7]
    rel_threshold: 0.04
    fallback: camera-height
  tandepth-fast:
    csf:
      cloth_resolution: 1.5
      class_threshold: 0.5
      rigidness: 1
      time_step: 1.0
      iterations: 30
      slope_smooth: true
      central_rows: 35
      size: [64, 128]
      max_range_factor: 8.0
      range_margin: 2.0
      trim_quantile: 0.002
      trim_pad: 0.05
      max_cloth_nodes: 2000000
      threads: 1
      detrend: none
      detrend_bin_m: 10.0
      cloth_budget: 6144
    use_csf: true
    semantic: false
    min_anchors: 10
    window: [5, 7]
    rel_threshold: 0.04
    fallback: camera-height
  tandepth-detrend:
    csf:
      cloth_resolution: 1.5
      class_threshold: 0.5
      rigidness: 1
      time_step: 1.0
      iterations: 30
      slope_smooth: true
      central_rows: 35
      size: [64, 128]
      max_range_factor: 8.0
      range_margin: 2.0
      trim_quantile: 0.002
      trim_pad: 0.05
      max_cloth_nodes: 2000000
      threads: 1
      detrend: quadratic
      detrend_bin_m: 10.0
      cloth_budget: 6144
    use_csf: true
    semantic: false
    min_anchors: 10
    window: [5, 7]
    rel_threshold: 0.04
    fallback: camera-height
  tandepth-robust:
    csf:
      cloth_resolution: 1.5
      class_threshold: 0.5
      rigidness: 1
      time_step: 1.0
      iterations: 30
      slope_smooth: true
      central_rows: 35
      size: [64, 128]
      max_range_factor: 8.0
      range_margin: 2.0
      trim_quantile: 0.002
      trim_pad: 0.05
      max_cloth_nodes: 2000000
      threads: 1
      detrend: quadratic
      detrend_bin_m: 10.0
      cloth_budget: 6144
    use_csf: true
    semantic: false
    min_anchors: 10
    window: [5, 7]
    rel_threshold: 0.04
    fallback: camera-height
    edge_tol: 0.08
    edge_window: 5
    loss: tukey
    unmasked_fallback: true
  tandepth-temporal:
    base: tandepth
    base_params:
      csf: {cloth_resolution: 1.5, class_threshold: 0.5, rigidness: 1, time_step: 0.65,
        iterations: 500, slope_smooth: true, central_rows: 35, size: null, max_range_factor: 8.0,
        range_margin: 2.0, trim_quantile: 0.002, trim_pad: 0.05, max_cloth_nodes: 2000000,
        threads: 1, detrend: none, detrend_bin_m: 10.0, cloth_budget: null}
      use_csf: true
      semantic: false
      min_anchors: 10
      window: [5, 7]
      rel_threshold: 0.04
      fallback: camera-height
    alpha: 0.5
    alpha_fallback: 0.1
    max_gap: 5
  flow-triangulation:
    offsets: [1, -1]
    preset: medium
    fb_tol_px: 1.0
    min_parallax_deg: 0.5
    max_reproj_px: 1.0
    min_coverage: 0.01
  tandepth-flow:
    offsets: [1, -1]
    preset: medium
    fb_tol_px: 1.0
    min_parallax_deg: 0.5
    max_reproj_px: 1.0
    min_coverage: 0.01
    csf: {cloth_resolution: 1.5, class_threshold: 0.5, rigidness: 1, time_step: 0.65,
      iterations: 500, slope_smooth: true, central_rows: 35, size: null, max_range_factor: 8.0,
      range_margin: 2.0, trim_quantile: 0.002, trim_pad: 0.05, max_cloth_nodes: 2000000,
      threads: 1, detrend: none, detrend_bin_m: 10.0, cloth_budget: null}
    use_csf: true
    min_anchors: 10
    fallback: camera-height
