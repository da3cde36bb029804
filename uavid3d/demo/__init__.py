"""``uavid3d demo``: the main job on the embedded default (the synthetic world), end to end.

1. synthesize the presets (``uavid3d.synth``: raw video frames, LiDAR, GDEM, GCPs, flight logs,
   simulated predictions of two relative-depth models);
2. build each scene through the real pipeline from the raw inputs only (``uavid3d.builder``:
   frames, SfM, georeferencing to the LiDAR, dense MVS, depth rendering, publish);
3. calibrate ``fixed`` on ``flat-urban`` (the paper calibrates on UAVid Germany val), then
   evaluate every scaling method on both models against the *built* dataset, as the paper
   evaluates against its COLMAP reconstructions;
4. put the results on a leaderboard (``<out>/leaderboard``) and run the paper's experiments on
   the built scenes (``uavid3d reproduce``'s library function, into ``<out>/reproduce``) for
   ``<out>/report.html``: Tables I-V with the paper's values beside, Fig. 3, Fig. 6, the CSF
   timing, the QA of the built scenes.

Each step is the library function the corresponding command runs; the demo only chains them.
Steps whose outputs exist are reused (the builder's own records decide for builds), so an
interrupted demo resumes. The HTML report: :mod:`.report`.
"""

from __future__ import annotations

import logging
import shlex
import time
from pathlib import Path

from ..errors import InputError
from ..logs import to_stderr
from .report import write_report

__all__ = ["run_demo", "DEMO_PRESETS", "QUICK_PRESETS", "DEMO_METHODS", "DEMO_FRAMES", "DEMO_SIZE"]

DEMO_PRESETS = ("flat-urban", "hilly-mixed", "flat-shallow", "hilly-lake")
QUICK_PRESETS = ("tiny",)
DEMO_MODELS = ("da-like", "ssl-like")
# The paper's camera-height and tandepth (full-resolution CSF, seconds per frame) beside our
# bounded 64x128 camera-height-fast (under 50 ms a frame on one core: docs/protocol.md 1.2).
DEMO_METHODS = ("reference-lsq", "fixed", "camera-height", "camera-height-fast", "tandepth", "tandepth-detrend",
                "tandepth-robust")
CALIBRATION_PRESET = "flat-urban"
# The demo's world: the presets' flights cut to 24 frames per sequence at 384x768 (the presets'
# defaults, 30 frames at 512x1024, take ~12 min per preset here; `uavid3d synth` and
# `uavid3d build` make those). Measured (camera centres vs GT after georeferencing, median):
# 24 frames at 384x768 keep every scene within 0.04-1.9 m; at 16 frames global SfM merged
# flat-shallow-a wrongly (centres ~150 m off) and hilly-mixed-a to 3.8 m; at 256x512 flat-urban-b
# reconstructed with a wrong shape.
DEMO_FRAMES = 24
DEMO_SIZE = (384, 768)
# Fusion on the image grid instead of twice its size (dense.fusion_upsample 1): ~40 % less
# dense-stage time for ~6 points of label coverage; the recipes keep 2.
DEMO_FUSION_UPSAMPLE = 1
# The report's experiments (Tables I-V, figures, CSF timing: ``uavid3d reproduce`` on the built
# scenes) on this many frames per scene; the leaderboard's evaluation above scores every frame.
DEMO_REPORT_FRAMES = 8


def recipes_dir() -> Path:
    """The repository's ``recipes/`` folder (the demo runs from a clone)."""
    d = Path(__file__).resolve().parents[2] / "recipes" / "synthetic"
    if not d.is_dir():
        raise InputError(f"{d}: missing; run the demo from a clone of the uavid3d repository")
    return d


def _log(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _synth_and_build(p: str, out: Path, seed: int, frames: int | None, size, fusion_upsample=None) -> dict:
    """One preset: synthesize it (unless done) and build its scenes; runs in a worker process."""
    from ..builder.pipeline import run_build
    from ..builder.recipe import load_recipes
    from ..synth import generate

    raw = out / "raw" / p
    timings: dict[str, float] = {}
    if not (raw / "world.json").exists():
        _log(f"synthesizing {p}")
        t0 = time.perf_counter()
        generate(p, raw, seed=seed, frames=frames, size=size, progress=False)
        timings[f"synth {p}"] = round(time.perf_counter() - t0, 1)
    datasets, stages = [], {}
    for recipe in load_recipes(recipes_dir() / f"{p}.yaml", inputs=raw):
        if size is not None:
            recipe.frames.size = [int(size[0]), int(size[1])]  # the camera spec rescales with it
        if fusion_upsample is not None:
            recipe.dense.fusion_upsample = fusion_upsample
        _log(f"building {recipe.scene}")
        t0 = time.perf_counter()
        # The demo shows every scene: one that misses its geometry bounds is published marked
        # (scene.json geometry_qa, the build stages in report.html) instead of left out.
        res = run_build(recipe, out / "build" / recipe.scene, accept_qa=True)
        timings[f"build {recipe.scene}"] = round(time.perf_counter() - t0, 1)
        datasets.append(str(res.dataset / res.scene))
        stages[res.scene] = res.stages
    return {"preset": p, "datasets": datasets, "stages": stages, "timings": timings}


def _evaluate_scene(scene_dir: str, raw: str, out: str, calibrations: dict[str, str]) -> dict:
    """Every demo method on both models' predictions for one built scene (one worker task:
    the two models share the scene's GDEM tile cache, so they run one after the other)."""
    from ..bench.evaluate import evaluate

    timings, dirs = {}, {}
    scene = Path(scene_dir).name
    for model in DEMO_MODELS:
        dst = Path(out) / "eval" / model / scene
        _log(f"evaluating {model} on {scene}")
        t0 = time.perf_counter()
        evaluate(scene_dir, Path(raw) / "predictions" / model, list(DEMO_METHODS), dst,
                 calibration=calibrations[model], gdem_cache=Path(out) / "gdem-cache" / scene)  # fmt: skip
        timings[f"evaluate {model} {scene}"] = round(time.perf_counter() - t0, 1)
        dirs[model] = str(dst)
    return {"scene": scene, "dirs": dirs, "timings": timings}


def _pool(n: int):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    # spawn: the workers start without the parent's native threads (open3d, COLMAP, OpenBLAS);
    # they log to stderr at the level the parent shows (a spawned process starts bare).
    level = logging.getLogger("uavid3d").getEffectiveLevel()
    return ProcessPoolExecutor(max(1, n), mp_context=mp.get_context("spawn"), initializer=to_stderr,
                               initargs=(level,))  # fmt: skip


def run_demo(out, *, quick: bool = False, seed: int = 0, frames: int | None = None, size=None,
             presets=None, workers: int | None = None) -> Path:  # fmt: skip
    """Run the demo into ``out``; returns the path of the HTML report.

    The presets are synthesized at ``size`` with ``frames`` per sequence (defaults
    :data:`DEMO_SIZE` and :data:`DEMO_FRAMES`, so that the whole demo fits in 15 minutes on two
    cores; ``--quick``: the tiny preset at its own size) and built, then evaluated, with one
    worker process per preset or scene (``workers``, default the number of cores)."""
    import os

    out = Path(out).resolve()
    presets = tuple(presets or (QUICK_PRESETS if quick else DEMO_PRESETS))
    if not quick:  # --quick keeps the tiny preset's own frames and size
        frames = DEMO_FRAMES if frames is None else frames
        size = DEMO_SIZE if size is None else size
    n_workers = workers or os.cpu_count() or 1
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    raw = {p: out / "raw" / p for p in presets}
    # 1-2. the synthetic world and the builder (from the raw inputs only), a preset per worker
    fu = None if quick else DEMO_FUSION_UPSAMPLE
    datasets, build_info = _synth_and_build_all(presets, out, seed, frames, size, fu, n_workers,
                                                timings)  # fmt: skip
    # 3. calibration (fixed scaling, on flat-urban like the paper's Germany val) and evaluation
    cals = _calibrate(presets, out, raw, datasets)
    results = _evaluate_all(presets, out, raw, datasets, cals, n_workers, timings)
    # 4. leaderboard and report
    _leaderboard(out / "leaderboard", results, quick, seed, presets, frames, size)
    timings["total"] = round(time.perf_counter() - t_start, 1)
    cal_preset = CALIBRATION_PRESET if CALIBRATION_PRESET in presets else presets[0]
    report = write_report(out, results, datasets, build_info, timings, raw=raw, models=DEMO_MODELS,
                          calibration_preset=cal_preset, max_frames=DEMO_REPORT_FRAMES,
                          workers=n_workers)  # fmt: skip
    _log(f"done in {timings['total']} s: {report}")
    return report


def _synth_and_build_all(presets, out: Path, seed: int, frames, size, fusion_upsample,
                         n_workers: int, timings: dict) -> tuple[dict[str, list[Path]], dict]:  # fmt: skip
    """Every preset through :func:`_synth_and_build`, one worker each; returns the built scene
    folders per preset and the build stages per scene."""
    datasets: dict[str, list[Path]] = {}
    build_info: dict[str, dict] = {}
    t0 = time.perf_counter()
    with _pool(min(n_workers, len(presets))) as pool:
        futs = [pool.submit(_synth_and_build, p, out, seed, frames, size, fusion_upsample)
                for p in presets]  # fmt: skip
        for f in futs:
            r = f.result()
            datasets[r["preset"]] = [Path(d) for d in r["datasets"]]
            build_info.update(r["stages"])
            timings.update(r["timings"])
    timings["synth + build (parallel)"] = round(time.perf_counter() - t0, 1)
    return datasets, build_info


def _calibrate(presets, out: Path, raw: dict, datasets: dict) -> dict[str, str]:
    """Fixed scaling of each model, calibrated on :data:`CALIBRATION_PRESET` (or the first
    preset) unless its calibration file exists; returns the files per model."""
    from ..bench.calibrate import calibrate

    cal_preset = CALIBRATION_PRESET if CALIBRATION_PRESET in presets else presets[0]
    cals = {}
    for model in DEMO_MODELS:
        cal = out / "calibration" / f"{model}.json"
        if not cal.exists():
            _log(f"calibrating fixed scaling of {model} on {cal_preset}")
            calibrate(datasets[cal_preset][0], raw[cal_preset] / "predictions" / model, cal)
        cals[model] = str(cal)
    return cals


def _evaluate_all(presets, out: Path, raw: dict, datasets: dict, cals: dict, n_workers: int,
                  timings: dict) -> dict[str, dict[str, Path]]:  # fmt: skip
    """Every built scene through :func:`_evaluate_scene`, one worker each; returns the
    evaluation folder per model and scene."""
    results: dict[str, dict[str, Path]] = {m: {} for m in DEMO_MODELS}
    jobs = [(str(s), str(raw[p]), str(out), cals) for p in presets for s in datasets[p]]
    t0 = time.perf_counter()
    with _pool(min(n_workers, len(jobs))) as pool:
        for r in pool.map(_evaluate_scene, *zip(*jobs, strict=True)):
            for model, d in r["dirs"].items():
                results[model][r["scene"]] = Path(d)
            timings.update(r["timings"])
    timings["evaluate (parallel)"] = round(time.perf_counter() - t0, 1)
    return results


def _leaderboard(lb: Path, results: dict, quick: bool, seed: int, presets, frames, size) -> None:
    """An entry per model and scene, then the rendered board."""
    from ..bench import leaderboard

    # The command that reproduces the entries (not this process's argv: paths differ per machine).
    cmd = ["uavid3d", "demo", *(["--quick"] if quick else []), "--seed", str(seed), "--presets", *presets]
    if frames is not None:
        cmd += ["--frames", str(frames)]
    if size is not None:
        cmd += ["--size", f"{size[0]}x{size[1]}"]
    for model, by_scene in results.items():
        for scene, d in by_scene.items():
            leaderboard.add_entry(d, lb, force=True, id=f"demo-{model}-{scene}",
                                  title=f"uavid3d demo: {model} on {scene} (synthetic, built)",
                                  board="synthetic", model=model, command=shlex.join(cmd))  # fmt: skip
    leaderboard.render(lb)
