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

import heapq
import itertools
import json
import logging
import shlex
import time
from pathlib import Path

from ..errors import InputError
from ..logs import to_stderr
from .report import write_report

__all__ = ["run_demo", "DEMO_PRESETS", "DEMO_SCENES", "QUICK_PRESETS", "DEMO_METHODS", "DEMO_FRAMES",
           "DEMO_SIZE"]

DEMO_PRESETS = ("flat-urban", "hilly-mixed", "flat-shallow", "hilly-lake")
# The scenes the demo builds: the one-sequence scene of each preset (every scene of the four
# presets, 288 frames with the two-sequence merges, took 75 min on the 2-core machine while it
# was shared; these four, 96 frames, 15.9 min on it quiet). Measured there, quiet: with
# flat-urban-a (48 frames) in place of flat-urban-b the demo ran past 13 min with two scenes
# still to build; at 16 frames per sequence it took 11.4 min, but flat-shallow-b's SfM came out
# bent (GCP RMSE 35.6 m), so the frames stay 24. ``--all-scenes`` builds every scene of the
# presets' recipes, the two-sequence merges included.
DEMO_SCENES = ("flat-urban-b", "hilly-mixed-b", "flat-shallow-b", "hilly-lake-b")
QUICK_PRESETS = ("tiny",)
DEMO_MODELS = ("da-like", "ssl-like")
# The online methods at their frame-rate configurations (bounded 64x128 CSF, under 50 ms a frame
# on one core: docs/protocol.md 1.2). The paper's camera-height and tandepth run CSF on the
# full-resolution prediction (0.3-10 s a frame, one cached CSF shared by both: ~95 % of the
# evaluation time when they were here); they are reported separately, in the report's Table I
# (`uavid3d reproduce` on the built scenes).
DEMO_METHODS = ("reference-lsq", "fixed", "camera-height-fast", "tandepth-fast", "tandepth-detrend",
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


def _synth(p: str, out: Path, seed: int, frames: int | None, size, scenes=None) -> dict:
    """Synthesize one preset (unless done): the sequences of its recipe's scenes in ``scenes``
    (None: every scene); returns those scenes, each with its number of sequences (the scheduler
    starts the larger builds first). Runs in a worker process."""
    from ..builder.recipe import load_recipes
    from ..synth import generate

    raw = out / "raw" / p
    recipes = [r for r in load_recipes(recipes_dir() / f"{p}.yaml", inputs=raw)
               if scenes is None or r.scene in scenes]  # fmt: skip
    seqs = {s.name for r in recipes for s in r.sequences}
    timings: dict[str, float] = {}
    world = raw / "world.json"
    have = set(json.loads(world.read_text()).get("rendered_sequences", seqs)) if world.exists() else set()
    if not seqs <= have:  # a resumed run that wants more scenes renders the union
        seqs = sorted(seqs | have)
        _log(f"synthesizing {p} ({' '.join(seqs)})")
        t0 = time.perf_counter()
        generate(p, raw, seed=seed, frames=frames, size=size, progress=False, sequences=seqs)
        timings[f"synth {p}"] = round(time.perf_counter() - t0, 1)
    return {"preset": p, "scenes": [(r.scene, len(r.sequences)) for r in recipes], "timings": timings}


def _build_scene(p: str, scene: str, out: Path, size, fusion_upsample=None) -> dict:
    """Build one scene of preset ``p`` from its raw inputs; runs in a worker process."""
    from ..builder.pipeline import run_build
    from ..builder.recipe import load_recipes

    (recipe,) = [r for r in load_recipes(recipes_dir() / f"{p}.yaml", inputs=out / "raw" / p) if r.scene == scene]
    if size is not None:
        recipe.frames.size = [int(size[0]), int(size[1])]  # the camera spec rescales with it
    if fusion_upsample is not None:
        recipe.dense.fusion_upsample = fusion_upsample
    _log(f"building {scene}")
    t0 = time.perf_counter()
    # The demo shows every scene: one that misses its geometry bounds is published marked
    # (scene.json geometry_qa, the build stages in report.html) instead of left out.
    res = run_build(recipe, out / "build" / scene, accept_qa=True)
    return {"preset": p, "scene": scene, "dataset": str(res.dataset / res.scene), "stages": res.stages,
            "timings": {f"build {scene}": round(time.perf_counter() - t0, 1)}}  # fmt: skip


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


def worker_pool(n: int):
    """A pool of ``n`` spawned worker processes that log like this one (the demo's, the
    reproduction inputs' and the demo-evaluation benchmark's)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    # spawn: the workers start without the parent's native threads (open3d, COLMAP, OpenBLAS);
    # they log to stderr at the level the parent shows (a spawned process starts bare).
    level = logging.getLogger("uavid3d").getEffectiveLevel()
    return ProcessPoolExecutor(max(1, n), mp_context=mp.get_context("spawn"), initializer=to_stderr,
                               initargs=(level,))  # fmt: skip


def run_demo(out, *, quick: bool = False, seed: int = 0, frames: int | None = None, size=None,
             presets=None, workers: int | None = None, all_scenes: bool = False) -> Path:  # fmt: skip
    """Run the demo into ``out``; returns the path of the HTML report.

    The presets' :data:`DEMO_SCENES` (``all_scenes``: every scene of their recipes; a preset
    none of whose scenes is listed: all of them) are synthesized at ``size`` with ``frames`` per
    sequence (defaults :data:`DEMO_SIZE` and :data:`DEMO_FRAMES`; ``--quick``: the tiny preset
    at its own size), built and evaluated as tasks on one pool of ``workers`` processes (default
    the number of cores; :class:`_Run`)."""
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
    # 1-3. the synthetic world, the builder (from the raw inputs only), the calibration of fixed
    # (on flat-urban like the paper's Germany val) and the evaluation, as tasks on one pool
    fu = None if quick else DEMO_FUSION_UPSAMPLE
    run = _Run(presets, out, seed, frames, size, fu, raw, None if all_scenes else DEMO_SCENES)
    run.run(n_workers)
    timings.update(run.timings)
    timings["synth + build + evaluate (one pool)"] = round(time.perf_counter() - t_start, 1)
    datasets, build_info, results = run.datasets(), run.build_info, run.results
    # 4. leaderboard and report
    _leaderboard(out / "leaderboard", results, quick, seed, presets, frames, size, all_scenes)
    timings["before the report"] = round(time.perf_counter() - t_start, 1)
    report = write_report(out, results, datasets, build_info, timings, raw=raw, models=DEMO_MODELS,
                          calibration_preset=run.cal_preset, max_frames=DEMO_REPORT_FRAMES,
                          workers=n_workers, t_start=t_start)  # fmt: skip
    _log(f"done in {time.perf_counter() - t_start:.1f} s ({timings['before the report']} s before the report's "
         f"paper experiments): {report}")
    return report


class _Run:
    """The demo's synthesis, builds and evaluations as tasks on one pool of ``n_workers``
    processes: a free worker takes the most urgent ready task (syntheses, which unlock builds;
    then builds, scenes of more sequences first; then evaluations, once ``fixed`` is
    calibrated), so no core idles while work is left (with a preset per worker, one long
    scene left the other core idle for minutes). Results do not depend on the order."""

    def __init__(self, presets, out: Path, seed: int, frames, size, fusion_upsample, raw: dict, scenes=None):
        self.presets, self.out, self.raw = presets, out, raw
        self.cal_preset = CALIBRATION_PRESET if CALIBRATION_PRESET in presets else presets[0]
        self.ready: list = []
        self._seq = itertools.count()  # ties keep the order of pushing
        self.order: dict[str, list[str]] = {}
        self.built: dict[str, Path] = {}
        self.build_info: dict[str, dict] = {}
        self.results: dict[str, dict[str, Path]] = {m: {} for m in DEMO_MODELS}
        self.cals: dict[str, str] | None = None
        self.timings: dict[str, float] = {}
        self.build_args = (out, size, fusion_upsample)
        for i, p in enumerate(presets):
            mine = [sc for sc in scenes or () if sc.rsplit("-", 1)[0] == p] or None
            self._push((0, 0, i), _synth, p, out, seed, frames, size, mine)

    def _push(self, prio, fn, *args) -> None:
        heapq.heappush(self.ready, (prio, next(self._seq), fn, args))

    def run(self, n_workers: int) -> None:
        from concurrent.futures import FIRST_COMPLETED, wait

        running: dict = {}
        with worker_pool(n_workers) as pool:
            while self.ready or running:
                while self.ready and len(running) < n_workers:
                    _, _, fn, args = heapq.heappop(self.ready)
                    running[pool.submit(fn, *args)] = fn
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    running.pop(f)
                    self._done(f.result())

    def _done(self, r: dict) -> None:
        self.timings.update(r["timings"])
        if "scenes" in r:  # a synthesis: its scenes are ready to build
            self.order[r["preset"]] = [s for s, _ in r["scenes"]]
            for s, n_seq in r["scenes"]:
                self._push((1, -n_seq, 0), _build_scene, r["preset"], s, *self.build_args)
        elif "dataset" in r:  # a build: evaluate it once fixed is calibrated
            self.built[r["scene"]] = Path(r["dataset"])
            self.build_info[r["scene"]] = r["stages"]
            if self.cals is None and r["scene"] == self.order[self.cal_preset][0]:
                self.cals = _calibrate(self.cal_preset, self.out, self.raw, self.built[r["scene"]])
                for s in self.built:
                    self._push_eval(s)
            elif self.cals is not None:
                self._push_eval(r["scene"])
        else:  # an evaluation
            for model, d in r["dirs"].items():
                self.results[model][r["scene"]] = Path(d)

    def _push_eval(self, scene: str) -> None:
        p = next(p for p, scenes in self.order.items() if scene in scenes)
        self._push((2, 0, 0), _evaluate_scene, str(self.built[scene]), str(self.raw[p]), str(self.out),
                   self.cals)  # fmt: skip

    def datasets(self) -> dict[str, list[Path]]:
        """The built scene folders per preset, in the recipes' order."""
        return {p: [self.built[s] for s in self.order[p]] for p in self.presets}


def _calibrate(cal_preset: str, out: Path, raw: dict, scene_dir: Path) -> dict[str, str]:
    """Fixed scaling of each model, calibrated on ``scene_dir`` (the first scene of
    :data:`CALIBRATION_PRESET`, or of the first preset) unless its calibration file exists;
    returns the files per model."""
    from ..bench.calibrate import calibrate

    cals = {}
    for model in DEMO_MODELS:
        cal = out / "calibration" / f"{model}.json"
        if not cal.exists():
            _log(f"calibrating fixed scaling of {model} on {cal_preset}")
            calibrate(scene_dir, raw[cal_preset] / "predictions" / model, cal)
        cals[model] = str(cal)
    return cals


def _leaderboard(lb: Path, results: dict, quick: bool, seed: int, presets, frames, size, all_scenes) -> None:
    """An entry per model and scene, then the rendered board."""
    from ..bench import leaderboard

    # The command that reproduces the entries (not this process's argv: paths differ per machine).
    cmd = ["uavid3d", "demo", *(["--quick"] if quick else []), *(["--all-scenes"] if all_scenes else []),
           "--seed", str(seed), "--presets", *presets]  # fmt: skip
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
