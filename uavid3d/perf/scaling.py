"""``uavid3d perf tandepth``: TanDepth per frame at 512x1024 with the CSF on a 64x128 depth map
(``tandepth-fast``, the Discussion's speed-up) next to the paper's configuration (``tandepth``:
full-resolution CSF), measured in the same run, on one core. ``uavid3d perf methods``: every
online method alone, on a good and a poor prediction, and the demo's methods on one frame.

The frame is analytic (``scaling.analytic``): a UAVid-Germany-like view (45 m AGL, 45 deg pitch,
72 deg HFOV) over flat ground with box buildings, and a Depth-Anything-like relative disparity
(exact disparity under an affine warp, a smooth 3 % warp and 0.2 % pixel noise: foundation models are smooth). The GDEM tile is
the paper's timing set-up: 221k points over 4.8 km^2 on the ground with 1.5 m of noise, projected
whole (no tile pruning) by the shared projector, so the figure holds the paper's full cost;
``tiles_ms`` is the same with the tile store's retrieval, what the pipeline really runs.
"""

from __future__ import annotations

import tempfile

import numpy as np

from .core import benchmark, median_cpu_ms, median_ms

__all__ = ["bench_frame"]


class _WholeTile:
    """A tile source that hands the projector every point (the paper's timing set-up)."""

    def __init__(self, pts):
        self.pts = pts

    def query_view(self, camera, cam_from_world, max_depth):
        return self.pts

    def agl(self, cam_from_world):  # pragma: no cover - frames carry their AGL here
        return float("nan")


def bench_frame(seed: int = 0):
    """(camera, pose, depth, rel, tile points, calibration dict) of the benchmark frame."""
    from ..camera import Camera, look_at
    from ..scaling.analytic import city, render, ssi_prediction

    cam = Camera.from_fov(72.0, 1024, 512)
    T = look_at([0.0, 0.0, 45.0], [0.0, 45.0, 0.0])
    depth, _ = render(cam, T, city(seed, n=45, extent=220, y0=15))
    s, t = 0.018, 0.0012
    rel = ssi_prediction(depth, scale=s, shift=t, noise=0.002, smooth_noise=0.03, seed=seed)
    rng = np.random.default_rng(seed)
    half = 500.0 * np.sqrt(4.8)
    n = 221_000
    pts = np.c_[rng.uniform(-half, half, (n, 2)) + [0, 600], rng.normal(0, 1.5, n)]
    # Rough calibration 20 % off (as a validation set of another scene would give).
    cal = {"format": "uavid3d-calibration", "scale": 1.2 * s, "shift": 0.8 * t}
    return cam, T, depth, rel, pts.astype(np.float32), cal


@benchmark("tandepth")
def _bench_tandepth(repeat: int) -> dict:
    from ..geo.tiles import TileStore, WorldFrame
    from ..ground import CSF_FAST, CSFParams, csf_ground_mask
    from ..metrics import compute_metrics
    from ..project import project_points
    from ..scaling import Frame, get_method

    cam, T, depth, rel, pts, cal = bench_frame()
    rng = (30.0, 150.0)
    whole = _WholeTile(pts)
    fast = get_method("tandepth-fast", calibration=cal)
    paper = get_method("tandepth", calibration=cal)  # full-resolution CSF (protocol 1.1)

    def frame(tiles):
        return Frame(cam, T, agl=45.0, depth_range=rng, tiles=tiles)

    t_fast = median_ms(lambda: fast.recover(rel, frame(whole)), repeat)
    t_paper = median_ms(lambda: paper.recover(rel, frame(whole)), max(5, repeat // 6), warmup=1)
    c_fast = median_cpu_ms(lambda: fast.recover(rel, frame(whole)), repeat)
    c_paper = median_cpu_ms(lambda: paper.recover(rel, frame(whole)), max(5, repeat // 6))
    with tempfile.TemporaryDirectory() as tmp:
        store = TileStore.write(tmp, pts, frame=WorldFrame("EPSG:32632", (0, 0, 0), "?"),
                                tile_size=250.0)  # fmt: skip
        t_tiles = median_ms(lambda: fast.recover(rel, frame(store)), repeat)
        n_retrieved = len(store.query_view(cam, T, rng[1]))
    # Breakdown of the fast path.
    s_bar, t_bar = cal["scale"], cal["shift"]
    t_csf = median_ms(lambda: csf_ground_mask(rel, cam, T, 45.0, s_bar=s_bar, t_bar=t_bar,
                                              params=CSF_FAST), repeat)  # fmt: skip
    t_proj = median_ms(lambda: project_points(pts, cam, T), repeat)
    scores = {}
    for name, m in (("fast", fast), ("paper", paper)):
        r = m.recover(rel, frame(whole))
        d = np.clip(r.depth, *rng)
        scores[name] = compute_metrics(d, depth, min_depth=rng[0], max_depth=rng[1])["abs_rel"]
        scores[name + "_anchors"] = r.n_anchors
    full_mask = csf_ground_mask(rel, cam, T, 45.0, s_bar=s_bar, t_bar=t_bar,
                                params=CSFParams(size=None)).mask  # fmt: skip
    small_mask = csf_ground_mask(rel, cam, T, 45.0, s_bar=s_bar, t_bar=t_bar, params=CSF_FAST).mask
    agree = float((full_mask == small_mask).mean())
    return {
        "image": "512x1024",
        "tile_points": len(pts),
        "csf_size": "64x128",
        "tandepth_ms": round(t_fast, 2),
        "paper_full_res_csf_ms": round(t_paper, 2),
        "ratio": round(t_paper / t_fast, 2),
        "tandepth_cpu_ms": round(c_fast, 2),
        "paper_full_res_csf_cpu_ms": round(c_paper, 2),
        "cpu_ratio": round(c_paper / c_fast, 2),
        "tandepth_with_tile_retrieval_ms": round(t_tiles, 2),
        "retrieved_points": int(n_retrieved),
        "csf_64x128_ms": round(t_csf, 2),
        "projection_221k_ms": round(t_proj, 2),
        "abs_rel": round(scores["fast"], 5),
        "abs_rel_paper": round(scores["paper"], 5),
        "abs_rel_delta": round(scores["fast"] - scores["paper"], 5),
        "anchors": scores["fast_anchors"],
        "anchors_paper": scores["paper_anchors"],
        "csf_mask_agreement": round(agree, 4),
    }


@benchmark("tandepth-flat-urban")
def _bench_flat_urban(repeat: int) -> dict:
    """Both configurations on synthetic ``flat-urban`` frames (``uavid3d.synth``, 4 frames per
    sequence, seed 0; the fixed pair calibrated on seed 1 as the paper did on a validation
    set): median time per frame and the AbsRel of each over the same frames."""
    try:
        from ..synth import generate
    except ImportError:  # pragma: no cover - the synthetic world is optional here
        return {"skipped": "uavid3d.synth is not available"}
    import time

    from ..bench.calibrate import calibrate
    from ..bench.evaluate import Predictions, iter_frames
    from ..geo.prepare import prepare_scene
    from ..metrics import compute_metrics
    from ..scaling import Frame, get_method

    with tempfile.TemporaryDirectory() as tmp:
        for seed in (0, 1):
            generate("flat-urban", f"{tmp}/w{seed}", seed=seed, frames=4, progress=False)
        cal = calibrate(f"{tmp}/w1/gt", f"{tmp}/w1/predictions/da-like", f"{tmp}/cal.json",
                        command=[])  # fmt: skip
        fast = get_method("tandepth-fast", calibration=cal)
        paper = get_method("tandepth", calibration=cal)
        times = {"fast": [], "paper": []}
        cpu = {"fast": [], "paper": []}
        scores = {"fast": [], "paper": []}
        tiles = {}
        for it in iter_frames(f"{tmp}/w0/gt", Predictions(f"{tmp}/w0/predictions/da-like")):
            sc, rec = it.scene, it.record
            if sc.scene_id not in tiles:
                tiles[sc.scene_id] = prepare_scene(sc, cache_dir=f"{tmp}/cache")
            lo, hi = sc.meta.depth_range
            for name, m in (("fast", fast), ("paper", paper)):
                f = Frame(rec.camera, rec.cam_from_world, agl=rec.agl_m, depth_range=(lo, hi),
                          tiles=tiles[sc.scene_id])  # fmt: skip
                t0, c0 = time.perf_counter(), time.process_time()
                r = m.recover(it.rel, f)
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
                scores[name].append(compute_metrics(np.clip(r.depth, lo, hi), it.gt,
                                                    min_depth=lo, max_depth=hi)["abs_rel"])  # fmt: skip
    tf, tp = np.median(times["fast"]) * 1e3, np.median(times["paper"]) * 1e3
    cf, cp = np.median(cpu["fast"]) * 1e3, np.median(cpu["paper"]) * 1e3
    af, ap = float(np.mean(scores["fast"])), float(np.mean(scores["paper"]))
    return {"frames": len(scores["fast"]), "tandepth_ms": round(tf, 2),
            "paper_full_res_csf_ms": round(tp, 2), "ratio": round(tp / tf, 2),
            "tandepth_cpu_ms": round(cf, 2), "paper_full_res_csf_cpu_ms": round(cp, 2),
            "cpu_ratio": round(cp / cf, 2),
            "abs_rel": round(af, 5), "abs_rel_paper": round(ap, 5),
            "abs_rel_delta": round(af - ap, 5)}  # fmt: skip



# Every method of the registry that runs online on one frame (flow needs other views; the
# temporal one needs a sequence), at its own configuration, and the demo's set on one frame.
ONLINE = ("fixed", "camera-height", "camera-height-fast", "camera-height-detrend", "tandepth",
          "tandepth-fast", "tandepth-detrend", "tandepth-robust")  # fmt: skip
FULL_RES_CSF = ("camera-height", "tandepth")  # the paper's configuration: reported apart
# The views: the benchmark frame (UAVid-like, 45 deg, 30-150 m) and a shallow one like
# flat-shallow / UFO Depth Chilia (62 m AGL, 30 deg below the horizon, 50-250 m), whose wide
# footprint is what made the unbounded CSF cloth large.
VIEWS = {"uavid": ([0.0, 0.0, 45.0], [0.0, 45.0, 0.0], (30.0, 150.0), 45.0),
         "shallow": ([0.0, 0.0, 62.0], [0.0, 107.4, 0.0], (50.0, 250.0), 62.0)}  # fmt: skip
# Protocol 1.1's CSF of the -fast variants (no bound on the cloth or the iterations): the
# baseline the bounded CSF (1.2) is measured against, in the same run.
UNBOUNDED = {"time_step": 0.65, "iterations": 500, "cloth_budget": None}


def _method(name: str, cal, **kw):
    from ..scaling import get_method, method_info

    cal_kw = {"calibration": cal} if method_info(name).needs_calibration else {}
    return get_method(name, **cal_kw, **kw)


def _time_method(m, rel, frame, repeat: int, cpu: dict | None = None, key: str = "") -> float:
    """Median wall ms of ``m`` on a fresh frame; with ``cpu``, also its median CPU ms (one
    thread: the per-core figure, which other jobs on a shared machine do not inflate) there."""
    n = max(3, repeat // 10) if m.name in FULL_RES_CSF else repeat
    wall = round(median_ms(lambda: m.recover(rel, frame()), n, warmup=1), 2)
    if cpu is not None:
        cpu[key or m.name] = round(median_cpu_ms(lambda: m.recover(rel, frame()), n), 2)
    return wall


def view_frame(view: str, seed: int = 0):
    """(camera, pose, depth, good rel, poor rel, depth range, AGL) of a view of ``VIEWS``: the
    good prediction as :func:`bench_frame`'s, the poor one a 30 % smooth warp (ssl-like)."""
    from ..camera import Camera, look_at
    from ..scaling.analytic import city, render, ssi_prediction

    eye, target, rng, agl = VIEWS[view]
    cam = Camera.from_fov(72.0, 1024, 512)
    T = look_at(eye, target)
    wide = view != "uavid"  # the same building density over the larger footprint
    scene = city(seed, n=160, extent=420, y0=20) if wide else city(seed, n=45, extent=220, y0=15)
    depth, _ = render(cam, T, scene)
    kw = {"scale": 0.018, "shift": 0.0012, "noise": 0.002, "seed": seed}
    good = ssi_prediction(depth, smooth_noise=0.03, **kw)
    poor = ssi_prediction(depth, smooth_noise=0.3, **kw)
    return cam, T, depth, good, poor, rng, agl


def _view_rows(view, cal, store, repeat) -> dict:
    """Per prediction: ms of every online method, of the -fast variants with protocol 1.1's
    unbounded CSF (``*_unbounded``) and the ratio, and the cloth nodes of each CSF."""
    from ..bench.evaluate_workers import FrameTiles
    from ..ground import CSF_FAST, CSFParams, csf_ground_mask
    from ..scaling import Frame

    cam, T, depth, good, poor, rng, agl = view_frame(view)
    out = {}
    for label, r in (("good", good), ("poor", poor)):
        def frame():
            return Frame(cam, T, agl=agl, depth_range=rng, tiles=FrameTiles(store))

        cpu: dict = {}
        row = {name: _time_method(_method(name, cal), r, frame, repeat,
                                  None if name in FULL_RES_CSF else cpu) for name in ONLINE}  # fmt: skip
        for name in ("camera-height-fast", "tandepth-fast"):
            old, key = _method(name, cal, csf=UNBOUNDED), name + "_unbounded"
            row[key] = _time_method(old, r, frame, max(3, repeat // 10), cpu, key)
            row[name + "_ratio"] = round(row[key] / row[name], 2)
            cpu[name + "_ratio"] = round(cpu[key] / cpu[name], 2)
        row["cpu_ms"] = cpu
        for key, p in (("paper", CSFParams()), ("fast", CSF_FAST),
                       ("fast_unbounded", CSFParams(size=(64, 128)))):  # fmt: skip
            g = csf_ground_mask(r, cam, T, agl, s_bar=cal["scale"], t_bar=cal["shift"], params=p,
                                max_depth=rng[1])  # fmt: skip
            row[f"csf_cloth_nodes_{key}"] = int(g.cloth_shape[0] * g.cloth_shape[1])
        out[label] = row
    return out


@benchmark("methods")
def _bench_methods(repeat: int) -> dict:
    """ms per 512x1024 frame (wall, and CPU in ``cpu_ms``) of every online method alone (a fresh
    frame each run: nothing shared), on two views (``VIEWS``) with a foundation-model-like
    prediction (``good``) and a poorer one (``poor``: a 30 % smooth warp, as the ssl-like
    model), with the CSF cloth each gives, the -fast variants also with protocol 1.1's unbounded
    CSF; and the demo's methods on the benchmark frame as ``uavid3d evaluate`` runs them (one
    shared frame: one CSF per configuration, one tile query), next to the same without the
    per-frame tile memo."""
    from ..bench.evaluate_workers import FrameTiles
    from ..demo import DEMO_METHODS
    from ..geo.tiles import TileStore, WorldFrame
    from ..scaling import Frame, is_offline

    cam, T, depth, rel, pts, cal = bench_frame()
    out: dict = {"image": "512x1024", "full_res_csf": list(FULL_RES_CSF)}
    with tempfile.TemporaryDirectory() as tmp:
        store = TileStore.write(tmp, pts, frame=WorldFrame("EPSG:32632", (0, 0, 0), "?"),
                                tile_size=250.0)  # fmt: skip
        for view in VIEWS:
            out[view] = _view_rows(view, cal, store, repeat)
        demo = [_method(n, cal) for n in DEMO_METHODS if not is_offline(n)]

        def demo_frame(memo):
            f = Frame(cam, T, agl=45.0, depth_range=(30.0, 150.0),
                      tiles=FrameTiles(store) if memo else store)  # fmt: skip
            for m in demo:
                m.recover(rel, f)

        n = max(3, repeat // 10)
        out["demo_frame_ms"] = round(median_ms(lambda: demo_frame(True), n, warmup=1), 2)
        out["demo_frame_no_tile_memo_ms"] = round(median_ms(lambda: demo_frame(False), n,
                                                            warmup=1), 2)  # fmt: skip
    # The target (per frame, one core) on the CPU figures; the wall ones are beside them.
    out["under_50ms"] = {f"{v}/{p}/{k}": out[v][p]["cpu_ms"][k] < 50 for v in VIEWS
                         for p in ("good", "poor") for k in ONLINE if k not in FULL_RES_CSF}  # fmt: skip
    return out
