"""``uavid3d perf dense`` and ``uavid3d perf fusion``: the dense stage's CPU hot paths at the
demo's frame size (384x768, :data:`uavid3d.demo.DEMO_SIZE`), each next to a baseline measured in
the same run, on one core.

The views: the MVS toy city (:mod:`uavid3d.mvs.testing`: flat ground and box buildings with a
procedural texture, rendered by ray casting with exact z-depth), flown like the demo's
``flat-urban`` forward sequences (45 m above the ground, 45 deg pitch, 72 deg HFOV, 3 m between
frames), with its COLMAP workspace of exact K and poses and sparse points sampled from the GT
depth, so the stage's own source selection and depth range (:mod:`uavid3d.mvs.views`) apply.

* ``dense``: :func:`uavid3d.mvs.planesweep.sweep_view` on the middle frame with the sources and
  depth range the dense stage picks (``CONFS["cpu-planesweep"]``), ms per reference frame,
  next to :func:`reference_sweep`: the same plane sweep with the coarse cost volume held in
  memory (planes x H x W) and the best-k source costs per plane by ``np.partition`` over the
  stacked sources -- the straightforward form that the sweep's running winner-take-all and
  running best-k insertion replace (the planesweep docstring's "no cost volume in memory" and
  "~10x faster than np.partition"); the full-resolution refinement is the same function in
  both. It computes the same thing, so its depth map must be identical
  (``identical_to_baseline``); AbsRel, delta1 and coverage against the exact depth are given for
  the candidate, so that speed cannot be bought with wrong depth. The consistency check and
  the normals (tens of ms) are not in the figure.
* ``fusion``: the stage's fusion step (:func:`uavid3d.mvs.dense.prepare_fusion_maps`, then
  pycolmap's ``stereo_fusion`` with the ``dense-labels`` preset on one thread) of exact depth
  maps (every pixel valid: an upper bound of the sweep's ~80 %) with normals from depth, ms
  per frame at the demo's ``fusion_upsample`` 1 next to the recipes' 2 (the baseline), with
  points per frame and the label coverage and AbsRel of the fused cloud projected back (the
  stage's labels, without the cloud cleaning) against the exact depth.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from .core import benchmark

__all__ = ["toy_views", "reference_sweep", "bench_dense", "bench_fusion"]

DEPTH_RANGE = (30.0, 150.0)  # flat-urban's, for the figures against the exact depth
_TOY: dict = {}  # (size, frames, seed) -> (TemporaryDirectory, root, names, gt, model)


def toy_views(size=None, n_frames: int = 9, seed: int = 0):
    """(workspace model, image names, exact depth per name) of the toy flight, rendered once
    per process into a temporary folder."""
    from ..demo import DEMO_SIZE
    from ..mvs import testing
    from ..mvs.colmap_io import read_workspace

    size = tuple(size or DEMO_SIZE)
    key = (size, n_frames, seed)
    if key not in _TOY:
        tmp = tempfile.TemporaryDirectory(prefix="uavid3d-perf-mvs-")
        root = Path(tmp.name)
        _, names, gt = testing.build(root, "flat", n_frames=n_frames, size=size, seed=seed,
                                     altitude=45.0, pitch_deg=45.0, step=3.0,
                                     hfov_deg=72.0)  # fmt: skip
        _TOY[key] = (tmp, root, names, gt, read_workspace(root / "workspace"))
    _, _, names, gt, model = _TOY[key]
    return model, names, gt


def _timed(fn, repeat: int, warmup: int = 1) -> tuple[float, float]:
    """Median wall and CPU ms of ``fn()`` over ``repeat`` runs after ``warmup``."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(max(1, repeat)):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall) * 1e3), float(np.median(cpu) * 1e3)


# -- the baseline of `dense` ---------------------------------------------------------------------
def _best_k_partition(stack: np.ndarray, k: int) -> np.ndarray:
    """planesweep's best-k mean by ``np.partition`` over the stacked source costs."""
    from ..mvs.planesweep import _INVALID

    k = min(k, len(stack))
    S = np.minimum(stack, _INVALID)  # a cost above the sentinel counts as no view, as there
    low = np.sort(S, axis=0) if k == len(S) else np.partition(S, list(range(k)), axis=0)[:k]
    v = (low < _INVALID).astype(np.float32)
    cnt = v.sum(axis=0)
    out = (low * v).sum(axis=0) / np.maximum(cnt, 1)
    np.copyto(out, _INVALID, where=cnt == 0)
    return out


def _coarse_volume(ref, srcs, inv: np.ndarray, p):
    """The coarse sweep with the cost volume in memory, then argmin over the planes."""
    from ..mvs import planesweep as ps

    H, W = ref.gray.shape
    win = p.window_coarse
    mu_i, inv_sd_i, var_i = ps._moments(ref.gray, win)
    Kr_inv = np.linalg.inv(ref.camera.K)
    n = np.array([0.0, 0.0, 1.0])
    vol = np.empty((len(inv), H, W), np.float32)
    for k, rho in enumerate(inv):
        costs = []
        for s in srcs:
            rel = s.pose @ np.linalg.inv(ref.pose)
            R, t = rel[:3, :3], rel[:3, 3]
            M = ps._S_INV @ (s.camera.K @ (R + rho * np.outer(t, n)) @ Kr_inv) @ ps._S
            flags = cv2.WARP_INVERSE_MAP
            J = cv2.warpPerspective(s.gray, M, (W, H), flags=cv2.INTER_LINEAR | flags,
                                    borderMode=cv2.BORDER_CONSTANT)  # fmt: skip
            border = ps._border_mask(s.gray.shape, win // 2 + 1)
            val = cv2.warpPerspective(border, M, (W, H), flags=cv2.INTER_NEAREST | flags,
                                      borderMode=cv2.BORDER_CONSTANT)  # fmt: skip
            costs.append(ps._zncc_cost(ref.gray, mu_i, inv_sd_i, J, val, win))
        vol[k] = _best_k_partition(np.stack(costs), p.best_k)
    vol[np.isnan(vol)] = np.inf
    kk = vol.argmin(axis=0)
    best = np.take_along_axis(vol, kk[None], 0)[0]
    cm = np.where(kk > 0, np.take_along_axis(vol, np.maximum(kk - 1, 0)[None], 0)[0], np.inf)
    last = len(inv) - 1
    cp = np.where(kk < last, np.take_along_axis(vol, np.minimum(kk + 1, last)[None], 0)[0], np.inf)
    step = float(inv[1] - inv[0]) if len(inv) > 1 else 0.0
    inner = np.isfinite(cm) & np.isfinite(cp)
    off = np.where(inner, ps._parabola(np.where(inner, cm, 0), best, np.where(inner, cp, 0)), 0)
    return inv[kk].astype(np.float32) + off * step, best, var_i


def _planes(ref, srcs, inv_lo: float, inv_hi: float, p) -> tuple:
    """The coarse sweep's inverse depths, as :func:`~uavid3d.mvs.planesweep.sweep_view` picks
    them, and the views at the sweep's scale."""
    from ..mvs import planesweep as ps

    rc = ps._resize_view(ref, p.sweep_scale)
    sc = [ps._resize_view(s, p.sweep_scale) for s in srcs]
    n = ps._plane_count(rc, sc, inv_lo, inv_hi, p.max_step_px)
    return np.linspace(inv_lo, inv_hi, int(np.clip(n, p.min_planes, p.max_planes))), rc, sc


def reference_sweep(ref, srcs, depth_range, params=None):
    """:func:`uavid3d.mvs.planesweep.sweep_view` with :func:`_coarse_volume` for its coarse
    sweep (module docstring): the same depth map and score, computed the straightforward way."""
    from ..mvs import planesweep as ps

    p = params or ps.SweepParams()
    inv_lo, inv_hi = 1.0 / float(depth_range[1]), 1.0 / float(depth_range[0])
    inv, rc, sc = _planes(ref, srcs, inv_lo, inv_hi, p)
    rho_c, cost_c, var_c = _coarse_volume(rc, sc, inv, p)
    H, W = ref.gray.shape
    if not p.refine:
        raise ValueError("the reference sweep follows the stage's configuration (refine on)")
    rho0 = cv2.resize(rho_c, (W, H), interpolation=cv2.INTER_LINEAR)
    rho, cost, var_i, sens = ps._refine(ref, srcs, rho0, float(inv[1] - inv[0]), p)
    score = (1.0 - cost).astype(np.float32)
    ok = (rho > inv_lo * 0.999) & (rho < inv_hi * 1.001) & (score >= p.min_zncc)
    ok &= var_i >= p.min_std**2
    ok &= sens * rho >= 1.0 / p.max_rel_err_px
    depth = np.where(ok, 1.0 / np.where(ok, rho, 1.0), 0).astype(np.float32)
    return depth, np.where(ok, score, 0).astype(np.float32)


# -- the benchmarks --------------------------------------------------------------------------------
def _dense_case(size, n_frames, seed):
    """The reference view (the middle frame), its sources and depth range as the stage picks
    them, the sweep parameters and the exact depth."""
    from ..mvs import views
    from ..mvs.cpu import load_gray
    from ..mvs.planesweep import SweepParams, View
    from ..mvs.stage import CONFS

    model, names, gt = toy_views(size, n_frames, seed)
    conf = CONFS["cpu-planesweep"]
    vc, dr = conf["views"], conf["depth_range"]
    ref = names[len(names) // 2]
    srcs = views.select_sources(model, ref, list(model.names), vc["num_sources"],
                                min_angle_deg=vc["min_angle_deg"],
                                opt_angle_deg=vc["opt_angle_deg"],
                                max_angle_deg=vc["max_angle_deg"])  # fmt: skip
    rng = views.depth_range(model, ref, lo_pct=dr["lo_pct"], hi_pct=dr["hi_pct"],
                            margin=tuple(dr["margin"]), clip=dr["clip"])  # fmt: skip

    def view(n):
        return View(load_gray(model.image_path(n)), model.cameras[n], model.poses[n])

    return view(ref), [view(s) for s in srcs], rng, SweepParams(**conf["sweep"]), gt[ref]


def bench_dense(repeat: int = 5, *, size=None, n_frames: int = 9, seed: int = 0) -> dict:
    from ..mvs import planesweep as ps
    from ..mvs.qa import depth_vs_gt

    ref, srcs, rng, p, gt = _dense_case(size, n_frames, seed)
    planes = len(_planes(ref, srcs, 1.0 / rng[1], 1.0 / rng[0], p)[0])
    wall, cpu = _timed(lambda: ps.sweep_view(ref, srcs, rng, p), repeat)
    wall_b, cpu_b = _timed(lambda: reference_sweep(ref, srcs, rng, p), repeat)
    depth, score = ps.sweep_view(ref, srcs, rng, p)
    depth_b, score_b = reference_sweep(ref, srcs, rng, p)
    acc = depth_vs_gt(depth, gt, DEPTH_RANGE)
    return {
        "image": f"{ref.gray.shape[0]}x{ref.gray.shape[1]}", "sources": len(srcs),
        "depth_range": [round(float(v), 2) for v in rng], "coarse_planes": planes,
        "sweep_ms": round(wall, 1), "reference_sweep_ms": round(wall_b, 1),
        "ratio": round(wall_b / wall, 2),
        "sweep_cpu_ms": round(cpu, 1), "reference_sweep_cpu_ms": round(cpu_b, 1),
        "cpu_ratio": round(cpu_b / cpu, 2),
        "identical_to_baseline": bool(np.array_equal(depth, depth_b)
                                      and np.array_equal(score, score_b)),
        "abs_rel": round(acc.get("abs_rel", float("nan")), 5),
        "fine_delta1": round(acc.get("fine_delta1", float("nan")), 4),
        "coverage": round(acc["coverage"], 4),
    }  # fmt: skip


def _fusion_workspace(root: Path, model, names, gt) -> Path:
    """The MVS workspace the stage's fusion reads, with the exact depth maps as its geometric
    maps and the stage's normals from them."""
    from ..mvs import colmap_io
    from ..mvs.geometry import normals_from_depth
    from ..mvs.stage import CONFS

    mvs = root / "mvs"
    colmap_io.write_workspace(mvs, model.names, model.cameras, model.poses,
                              image_dir=model.root / "images", points=model.points,
                              shift_principal_point=True)  # fmt: skip
    colmap_io.write_configs(mvs, names, None)
    nc = CONFS["cpu-planesweep"]["normals"]
    for n in names:
        nrm = normals_from_depth(gt[n], model.cameras[n], step=nc["step"], smooth=nc["smooth"])
        d = np.where(np.abs(nrm).sum(axis=2) > 0, gt[n], 0).astype(np.float32)
        colmap_io.write_array(mvs / "stereo/depth_maps" / f"{n}.geometric.bin", d)
        colmap_io.write_array(mvs / "stereo/normal_maps" / f"{n}.geometric.bin", nrm)
    return mvs


def _labels_vs_gt(points, model, names, gt) -> dict:
    from ..mvs.dense import render_labels
    from ..mvs.qa import depth_vs_gt, summarize_depth_vs_gt
    from ..mvs.stage import CONFS

    lc = CONFS["cpu-planesweep"]["labels"]
    rows = [depth_vs_gt(d, gt[n], DEPTH_RANGE) for n, d in render_labels(
        points.astype(np.float32), model.cameras, model.poses, names, window=tuple(lc["window"]),
        rel_threshold=lc["rel_threshold"])]  # fmt: skip
    return summarize_depth_vs_gt(rows) or {"coverage": 0.0, "abs_rel": float("nan")}


@contextlib.contextmanager
def _quiet_colmap():
    """pycolmap's fusion log (a dozen lines per frame on stderr) down to warnings."""
    import pycolmap

    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 1
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def bench_fusion(repeat: int = 5, *, size=None, n_frames: int = 9, seed: int = 0) -> dict:
    from ..mvs.dense import fuse, prepare_fusion_maps
    from ..mvs.stage import CONFS

    model, names, gt = toy_views(size, n_frames, seed)
    conf = CONFS["cpu-planesweep"]
    out: dict = {"image": f"{gt[names[0]].shape[0]}x{gt[names[0]].shape[1]}", "frames": len(names),
                 "preset": "dense-labels", "threads": 1}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="uavid3d-perf-fusion-") as td, _quiet_colmap():
        tmp = Path(td)
        mvs = _fusion_workspace(tmp, model, names, gt)
        for factor, key in ((1, "upsample1"), (2, "upsample2")):
            def run(factor=factor):
                fws = prepare_fusion_maps(mvs, tmp / f"fusion{factor}", names, factor)
                ply = tmp / f"fused{factor}.ply"
                return fuse(fws, ply, options=conf["fusion"], num_threads=1)[0]

            pts = run()  # also the warm-up
            wall, cpu = _timed(run, max(1, repeat // 2), warmup=0)
            acc = _labels_vs_gt(pts, model, names, gt)
            out[f"{key}_ms_per_frame"] = round(wall / len(names), 1)
            out[f"{key}_cpu_ms_per_frame"] = round(cpu / len(names), 1)
            out[f"{key}_points_per_frame"] = int(round(len(pts) / len(names)))
            out[f"{key}_label_coverage"] = round(acc["coverage"], 4)
            out[f"{key}_label_abs_rel"] = round(acc["abs_rel"], 5)
    for key, unit in (("ratio", "ms_per_frame"), ("cpu_ratio", "cpu_ms_per_frame")):
        out[key] = round(out[f"upsample2_{unit}"] / out[f"upsample1_{unit}"], 2)
    return out


@benchmark("dense")
def _bench_dense(repeat: int) -> dict:
    return bench_dense(max(3, repeat // 3))


@benchmark("fusion")
def _bench_fusion(repeat: int) -> dict:
    return bench_fusion(repeat)
