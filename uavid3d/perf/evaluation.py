"""``uavid3d perf evaluation``: the demo's evaluation phase as it is now next to the
configuration it had when issue 17 was filed, on the same frames in one run.

The frames: one scene of a synthetic preset at the demo's size (``flat-urban-b``: 24 frames at
384x768, :data:`uavid3d.demo.DEMO_FRAMES` / :data:`~uavid3d.demo.DEMO_SIZE`), scored against its
exact ground truth (``gt/``) with the ``da-like`` predictions, ``fixed`` calibrated on scene
``a`` of the same world (as ``uavid3d reproduce`` without ``--data`` calibrates on
``flat-urban-a``), by :func:`uavid3d.bench.evaluate.evaluate`:

* ``issue``: :data:`ISSUE_METHODS` (with ``camera-height``, the paper's full-resolution CSF) on
  one process (``workers=1``);
* ``now``: :data:`uavid3d.demo.DEMO_METHODS` (read at run time) on ``os.cpu_count()`` processes.

Both run today's code: the figure is what the configuration change buys, not older code. The
GDEM tiles are prepared once before either timed run (both read the same cache). This is the
one benchmark that uses several cores: ``perf`` pins its own process to one thread
(:mod:`.core`), which does not bind the worker processes ``evaluate`` spawns; for the two timed
runs the pins of this process are lifted too (OpenCV and BLAS back to their defaults), so the
issue-time run is one process as the demo ran it. ``cpu_s_per_frame`` counts this process and
its finished children (``resource.RUSAGE_CHILDREN``). ``identical_rows``: the per-frame rows
(``per_frame.csv`` without the timing column) of the methods both runs have are equal.
``*_method_ms``: each method's median ``recover`` time per frame in the first run of each (the
``now`` ones with the worker processes sharing the cores).

:func:`demo_evaluation_phase` (``uavid3d perf --demo-evaluation DEMO_OUT``) times the same two
configurations on the whole evaluation phase of a finished demo run instead: every built scene,
both models, on the demo's pool of worker processes.
"""

from __future__ import annotations

import contextlib
import csv
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from .core import benchmark

__all__ = ["ISSUE_METHODS", "bench_evaluation", "compare_rows", "demo_evaluation_phase"]

# The demo's methods when issue 17 was filed (camera-height: the paper's full-resolution CSF).
ISSUE_METHODS = ("reference-lsq", "fixed", "camera-height", "tandepth", "tandepth-detrend",
                 "tandepth-robust")  # fmt: skip
MODEL = "da-like"


@contextlib.contextmanager
def _unpinned():
    """OpenCV's and BLAS's thread pools at their defaults (all cores) inside, as before after."""
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(-1)  # < 0: OpenCV's default
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - then nothing was pinned by perf either
        limits = contextlib.nullcontext()
    else:
        limits = threadpool_limits(os.cpu_count() or 1)
    try:
        with limits:
            yield
    finally:
        cv2.setNumThreads(before)


def _cpu_s() -> float:
    """CPU seconds of this process and of its children that have ended."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def compare_rows(a: list[dict], b: list[dict], methods) -> tuple[bool, int]:
    """Whether the rows of ``methods`` (without ``ms``) are equal and in the same order in both
    lists of ``per_frame.csv`` rows, and how many rows that is."""
    keep = set(methods)

    def strip(rows):
        return [{k: v for k, v in r.items() if k != "ms"} for r in rows if r["method"] in keep]

    sa, sb = strip(a), strip(b)
    return sa == sb, len(sa)


def _method_ms(rows: list[dict]) -> dict:
    """Median ms per frame of each method (the ``ms`` column: ``recover`` alone)."""
    by: dict[str, list] = {}
    for r in rows:
        by.setdefault(r["method"], []).append(float(r["ms"]))
    return {m: round(float(np.median(v)), 1) for m, v in by.items()}


def _world(tmp: Path, preset: str, frames: int, size, seed: int) -> Path:
    from ..synth import generate

    return generate(preset, tmp / "world", seed=seed, frames=frames, size=size, progress=False)


def _prepare(world: Path, scene: str, calibration_scene: str, tmp: Path):
    """The calibration file, the GDEM cache (tiles of ``scene`` prepared) and the scene."""
    from ..bench.calibrate import calibrate
    from ..bench.evaluate import open_scenes
    from ..geo.prepare import prepare_scene

    cal = tmp / "calibration.json"
    calibrate(world / "gt", world / "predictions" / MODEL, cal, scenes=[calibration_scene],
              command=["uavid3d", "perf", "evaluation"])  # fmt: skip
    sc = next(s for s in open_scenes(world / "gt") if s.scene_id == scene)
    cache = tmp / "gdem-cache"
    prepare_scene(sc, cache_dir=cache)
    return cal, cache, sc


def _timed_eval(world: Path, methods, out: Path, *, scene: str, cal: Path, cache: Path,
                workers: int) -> tuple[float, float]:  # fmt: skip
    """(wall s, CPU s) of one ``evaluate`` of ``scene``."""
    from ..bench.evaluate import evaluate

    t0, c0 = time.perf_counter(), _cpu_s()
    evaluate(world / "gt", world / "predictions" / MODEL, list(methods), out, calibration=cal,
             scenes=[scene], gdem_cache=cache, workers=workers,
             command=["uavid3d", "perf", "evaluation"])  # fmt: skip
    return time.perf_counter() - t0, _cpu_s() - c0


def bench_evaluation(runs: int = 1, *, preset: str = "flat-urban", scene: str | None = None,
                     frames: int | None = None, size=None, seed: int = 0, world: Path | None = None,
                     workers: int | None = None) -> dict:  # fmt: skip
    """Seconds per frame of both configurations (median of ``runs`` each) on ``scene``
    (default ``<preset>-b``) of ``world`` (default: ``preset`` generated at ``frames`` per
    sequence and ``size``, the demo's by default), calibrated on ``<preset>-a``."""
    from ..demo import DEMO_FRAMES, DEMO_METHODS, DEMO_SIZE

    scene = scene or f"{preset}-b"
    workers = workers or os.cpu_count() or 1
    with tempfile.TemporaryDirectory(prefix="uavid3d-perf-eval-") as td:
        tmp = Path(td)
        if world is None:
            world = _world(tmp, preset, frames or DEMO_FRAMES, size or DEMO_SIZE, seed)
        world = Path(world)
        cal, cache, sc = _prepare(world, scene, f"{preset}-a", tmp)
        cam = sc.frames[0].camera
        times: dict[str, list] = {"issue": [], "now": []}
        configs = {"issue": (ISSUE_METHODS, 1), "now": (tuple(DEMO_METHODS), workers)}
        with _unpinned():
            for i in range(max(1, runs)):
                for key in (("issue", "now") if i % 2 == 0 else ("now", "issue")):
                    methods, w = configs[key]
                    times[key].append(_timed_eval(world, methods, tmp / f"{key}{i}", scene=scene,
                                                  cal=cal, cache=cache, workers=w))  # fmt: skip
        shared = [m for m in ISSUE_METHODS if m in DEMO_METHODS]
        rows_issue = _rows(tmp / "issue0" / "per_frame.csv")
        rows_now = _rows(tmp / "now0" / "per_frame.csv")
        same, n_rows = compare_rows(rows_issue, rows_now, shared)
        for i in range(1, max(1, runs)):  # and every later run gives the same rows again
            for key in ("issue", "now"):
                rows = _rows(tmp / f"{key}{i}" / "per_frame.csv")
                same &= compare_rows(rows_issue, rows, shared)[0]
        n_frames = len({r["frame_id"] for r in rows_issue})  # the frames scored (GT in range)
    per = {k: [(t / n_frames, c / n_frames) for t, c in v] for k, v in times.items()}
    wall = {k: float(np.median([p[0] for p in v])) for k, v in per.items()}
    cpu = {k: float(np.median([p[1] for p in v])) for k, v in per.items()}
    return {
        "scene": scene, "frames": n_frames, "image": f"{cam.height}x{cam.width}", "model": MODEL,
        "runs": max(1, runs),
        "cores": f"multi-process: the 'now' run on {workers} worker processes "
                 f"(os.cpu_count() = {os.cpu_count()}); the only perf benchmark not on one core",
        "issue_methods": list(ISSUE_METHODS), "issue_workers": 1,
        "now_methods": list(DEMO_METHODS), "now_workers": workers,
        "issue_s_per_frame": round(wall["issue"], 3), "now_s_per_frame": round(wall["now"], 3),
        "ratio": round(wall["issue"] / wall["now"], 2),
        "issue_cpu_s_per_frame": round(cpu["issue"], 3),
        "now_cpu_s_per_frame": round(cpu["now"], 3),
        "cpu_ratio": round(cpu["issue"] / cpu["now"], 2),
        "shared_methods": shared, "shared_rows": n_rows, "identical_rows": bool(same),
        "issue_method_ms": _method_ms(rows_issue), "now_method_ms": _method_ms(rows_now),
    }  # fmt: skip


def _eval_task(scene_dir: str, pred: str, methods, out: str, cal: str, cache: str) -> tuple[str, str]:
    from ..bench.evaluate import evaluate

    evaluate(scene_dir, pred, list(methods), out, calibration=cal, gdem_cache=cache)
    return scene_dir, out


def demo_evaluation_phase(demo_out, *, workers: int | None = None) -> dict:
    """The evaluation phase of a finished ``uavid3d demo`` run (``demo_out``: its built scenes,
    both models' predictions, its calibrations and GDEM cache) in both configurations, one after
    the other on the same machine: every (scene, model) an ``evaluate`` task on a pool of
    ``workers`` processes (default the cores; the demo's layout), with :data:`ISSUE_METHODS`
    (``issue``) and with :data:`uavid3d.demo.DEMO_METHODS` (``now``). Only the methods differ,
    so the ratio is what the frame-rate configurations buy on the demo's own frames (the
    full-resolution CSF's cost depends on the scene and the prediction: ``perf methods``)."""
    from ..demo import DEMO_METHODS, DEMO_MODELS, worker_pool
    from ..errors import InputError
    from ..store import read_scene

    out = Path(demo_out)
    scenes = sorted(m.parent for m in out.glob("build/*/dataset/*/MANIFEST.json"))
    if not scenes:
        raise InputError(f"{out}: no built scene (build/*/dataset/*/MANIFEST.json); run uavid3d demo --out {out}")
    tasks = []
    for sc in scenes:
        preset = sc.name.rsplit("-", 1)[0]
        for model in DEMO_MODELS:
            pred, cal = out / "raw" / preset / "predictions" / model, out / "calibration" / f"{model}.json"
            if not pred.is_dir() or not cal.is_file():
                raise InputError(f"{out}: {pred} or {cal} missing: not a finished demo folder")
            tasks.append((str(sc), str(pred), str(cal), str(out / "gdem-cache" / sc.name), model))
    n_frames = sum(len(read_scene(sc).frames) for sc in scenes) * len(DEMO_MODELS)
    workers = workers or os.cpu_count() or 1
    figs: dict = {}
    with tempfile.TemporaryDirectory(prefix="uavid3d-perf-demo-eval-") as td:
        tmp = Path(td)
        for key, methods in (("issue", ISSUE_METHODS), ("now", tuple(DEMO_METHODS))):
            t0, c0 = time.perf_counter(), _cpu_s()
            with worker_pool(min(workers, len(tasks))) as pool:
                futs = [pool.submit(_eval_task, sc, pred, methods, str(tmp / key / m / Path(sc).name), cal, cache)
                        for sc, pred, cal, cache, m in tasks]  # fmt: skip
                for f in futs:
                    f.result()
            figs[key] = (time.perf_counter() - t0, _cpu_s() - c0)
        shared = [m for m in ISSUE_METHODS if m in DEMO_METHODS]
        same, n_rows = True, 0
        for sc, _, _, _, m in tasks:
            ok, n = compare_rows(_rows(tmp / "issue" / m / Path(sc).name / "per_frame.csv"),
                                 _rows(tmp / "now" / m / Path(sc).name / "per_frame.csv"), shared)  # fmt: skip
            same, n_rows = same and ok, n_rows + n
    (wi, ci), (wn, cn) = figs["issue"], figs["now"]
    return {
        "demo": str(out), "scenes": [sc.name for sc in scenes], "models": list(DEMO_MODELS),
        "frame_evaluations": n_frames, "workers": workers,
        "issue_methods": list(ISSUE_METHODS), "now_methods": list(DEMO_METHODS),
        "issue_s": round(wi, 1), "now_s": round(wn, 1), "ratio": round(wi / wn, 2),
        "issue_cpu_s": round(ci, 1), "now_cpu_s": round(cn, 1), "cpu_ratio": round(ci / cn, 2),
        "shared_methods": shared, "shared_rows": n_rows, "identical_rows": bool(same),
    }  # fmt: skip


@benchmark("evaluation")
def _bench(repeat: int) -> dict:
    # ~20 s per pair of runs at the demo's size: at least 3 (a median), one per 10 repeats.
    return bench_evaluation(max(3, repeat // 10))
