"""Scale-recovery methods: one module per method and a registry.

>>> from uavid3d.scaling import get_method, Frame
>>> m = get_method("tandepth", calibration="calib.json")      # doctest: +SKIP
>>> res = m.recover(rel_disparity, Frame(camera, cam_from_world, agl=45.0, tiles=tiles))  # doctest: +SKIP
>>> res.depth, res.scale, res.shift, res.n_anchors, res.fallback                          # doctest: +SKIP

Methods: ``reference-median``, ``reference-lsq`` (offline, need GT), ``none`` (metric
predictions as they are), ``fixed``, ``camera-height`` and ``tandepth`` (the paper's
configurations), the variants beyond the paper ``camera-height-fast``, ``camera-height-detrend``,
``tandepth-fast``, ``tandepth-detrend``, ``tandepth-robust`` (docs/protocol.md says what each
changes), ``temporal`` / ``tandepth-temporal``, and the optical-flow baseline of Table II
``flow-triangulation`` / ``tandepth-flow`` (flow depth with the metric poses).
What the benchmark needs to know about each (offline or online, needs GDEM tiles, needs a
calibration, its fallback) lives on the method class: ``method_info(name)``,
``list_methods(offline=...)``, ``is_offline(spec)``.
"""

from .base import (
    DISPARITY_POLICY,
    PRED_KINDS,
    Calibration,
    Frame,
    Method,
    MethodInfo,
    ScaleResult,
    aligned_to_depth,
    frame_agl,
    frame_disparity,
    get_method,
    is_offline,
    list_methods,
    load_calibration,
    method_info,
    parse_method_spec,
    register_method,
    to_disparity,
)

__all__ = [
    "Frame",
    "ScaleResult",
    "Method",
    "Calibration",
    "load_calibration",
    "get_method",
    "list_methods",
    "method_info",
    "is_offline",
    "MethodInfo",
    "parse_method_spec",
    "register_method",
    "aligned_to_depth",
    "to_disparity",
    "frame_disparity",
    "frame_agl",
    "PRED_KINDS",
    "DISPARITY_POLICY",
]
