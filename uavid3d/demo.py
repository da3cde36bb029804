"""``uavid3d demo``: the main job on the embedded default (the synthetic world), end to end.

1. synthesize the presets (``uavid3d.synth``: raw video frames, LiDAR, GDEM, GCPs, flight logs,
   simulated predictions of two relative-depth models);
2. build each scene through the real pipeline from the raw inputs only (``uavid3d.build``:
   frames, SfM, georeferencing to the LiDAR, dense MVS, depth rendering, publish);
3. calibrate ``fixed`` on ``flat-urban`` (the paper calibrates on UAVid Germany val), then
   evaluate every scaling method on both models against the *built* dataset, as the paper
   evaluates against its COLMAP reconstructions;
4. put the results on a leaderboard (``<out>/leaderboard``) and write ``<out>/report.html`` with
   the tables, qualitative error maps (paper Fig. 6) and depth histograms (paper Fig. 3b).

Each step is the library function the corresponding command runs; the demo only chains them.
Steps whose outputs exist are reused (the builder's own records decide for builds), so an
interrupted demo resumes.
"""

from __future__ import annotations

import base64
import html
import json
import time
from pathlib import Path

from .errors import InputError

__all__ = ["run_demo", "DEMO_PRESETS", "QUICK_PRESETS", "DEMO_METHODS", "register"]

DEMO_PRESETS = ("flat-urban", "hilly-mixed", "flat-shallow", "hilly-lake")
QUICK_PRESETS = ("tiny",)
DEMO_MODELS = ("da-like", "ssl-like")
DEMO_METHODS = ("reference-lsq", "fixed", "camera-height", "tandepth", "tandepth-robust")
CALIBRATION_PRESET = "flat-urban"


def recipes_dir() -> Path:
    """The repository's ``recipes/`` folder (the demo runs from a clone)."""
    d = Path(__file__).resolve().parents[1] / "recipes" / "synthetic"
    if not d.is_dir():
        raise InputError(f"{d}: missing; run the demo from a clone of the uavid3d repository")
    return d


def _log(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def run_demo(out, *, quick: bool = False, seed: int = 0, frames: int | None = None,
             presets=None, workers: int | None = None) -> Path:  # fmt: skip
    """Run the demo into ``out``; returns the path of the HTML report."""
    from .bench import leaderboard
    from .build.pipeline import run_build
    from .build.recipe import load_recipes
    from .calibrate import calibrate
    from .evaluate import evaluate
    from .synth import generate

    out = Path(out)
    presets = tuple(presets or (QUICK_PRESETS if quick else DEMO_PRESETS))
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    def timed(name, fn):
        t0 = time.perf_counter()
        r = fn()
        timings[name] = round(time.perf_counter() - t0, 1)
        return r

    # 1. the synthetic world
    raw = {}
    for p in presets:
        raw[p] = out / "raw" / p
        if not (raw[p] / "world.json").exists():
            _log(f"synthesizing {p}")
            timed(f"synth {p}", lambda p=p: generate(p, raw[p], seed=seed, frames=frames))

    # 2. the builder, from the raw inputs only
    datasets: dict[str, list[Path]] = {}
    build_info: dict[str, dict] = {}
    for p in presets:
        for recipe in load_recipes(recipes_dir() / f"{p}.yaml", inputs=raw[p]):
            _log(f"building {recipe.scene}")
            res = timed(f"build {recipe.scene}",
                        lambda r=recipe, p=p: run_build(r, out / "build" / r.scene, workers=workers))  # fmt: skip
            datasets.setdefault(p, []).append(res.dataset / res.scene)
            build_info[res.scene] = res.stages

    # 3. calibration and evaluation
    cal_preset = CALIBRATION_PRESET if CALIBRATION_PRESET in presets else presets[0]
    results: dict[str, dict[str, Path]] = {}
    for model in DEMO_MODELS:
        cal = out / "calibration" / f"{model}.json"
        if not cal.exists():
            _log(f"calibrating fixed scaling of {model} on {cal_preset}")
            calibrate(datasets[cal_preset][0], raw[cal_preset] / "predictions" / model, cal)
        for p in presets:
            for scene_dir in datasets[p]:
                dst = out / "eval" / model / scene_dir.name
                _log(f"evaluating {model} on {scene_dir.name}")
                timed(f"evaluate {model} {scene_dir.name}", lambda s=scene_dir, d=dst: evaluate(
                    s, raw[p] / "predictions" / model, list(DEMO_METHODS), d, calibration=cal,
                    gdem_cache=out / "gdem-cache"))  # fmt: skip
                results.setdefault(model, {})[scene_dir.name] = dst

    # 4. leaderboard and report
    lb = out / "leaderboard"
    for model, by_scene in results.items():
        for scene, d in by_scene.items():
            leaderboard.add_entry(d, lb, force=True, id=f"demo-{model}-{scene}",
                                  title=f"uavid3d demo: {model} on {scene} (synthetic)",
                                  board="synthetic", model=model)  # fmt: skip
    leaderboard.render(lb)
    timings["total"] = round(time.perf_counter() - t_start, 1)
    report = write_report(out, results, datasets, build_info, timings)
    _log(f"done in {timings['total']} s: {report}")
    return report


def _img(path: Path, width: int = 480) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img src="data:image/png;base64,{data}" width="{width}" alt="{html.escape(path.name)}">'


def write_report(out: Path, results, datasets, build_info, timings) -> Path:
    """A self-contained HTML page (images inlined, no network resources)."""
    from .store import atomic_write_bytes

    parts = ["<!doctype html><meta charset='utf-8'><title>uavid3d demo report</title>",
             "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px}"
             "pre{background:#f6f6f6;padding:8px}</style>",
             "<h1>uavid3d demo report</h1>",
             "<p>Synthetic world (exact ground truth), built through the real pipeline, scored "
             "with protocol 1.0 against the built depth labels.</p>"]  # fmt: skip
    for model, by_scene in results.items():
        parts.append(f"<h2>Model {html.escape(model)}</h2>")
        for scene, d in by_scene.items():
            parts.append(f"<h3>{html.escape(scene)}</h3>")
            table = d / "table.md"
            if table.exists():
                parts.append(f"<pre>{html.escape(table.read_text())}</pre>")
            maps = sorted((d / "error_maps").glob("*.png"))[:4]
            parts.append("".join(_img(m) for m in maps))
    parts.append("<h2>Built scenes: QA</h2>")
    for p, dirs in datasets.items():
        for s in dirs:
            for png in sorted(s.glob("qa/*.png")):
                parts.append(f"<h3>{html.escape(s.name)}: {html.escape(png.stem)}</h3>{_img(png, 900)}")
            qa = s / "qa" / "qa.json"
            if qa.exists():
                parts.append(f"<pre>{html.escape(qa.read_text()[:4000])}</pre>")
    parts.append(f"<h2>Timings (s)</h2><pre>{html.escape(json.dumps(timings, indent=1))}</pre>")
    parts.append(f"<h2>Build stages</h2><pre>{html.escape(json.dumps(build_info, indent=1, default=str)[:20000])}</pre>")
    path = out / "report.html"
    atomic_write_bytes(path, "\n".join(parts).encode())
    return path


def register(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run the whole job on the synthetic world (synth, build, evaluate, leaderboard)",
        description="Synthesize the presets, build them through the real pipeline, evaluate all "
        "scaling methods on the simulated predictions of both model presets, render the "
        "leaderboard and an HTML report. Resumes where an interrupted run stopped.",
    )
    p.add_argument("--out", default="demo-out", help="output folder (default demo-out)")
    p.add_argument("--quick", action="store_true", help="the tiny preset only (minutes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic world")
    p.add_argument("--frames", type=int, default=None, help="frames per sequence (preset default)")
    p.add_argument("--presets", nargs="+", default=None, help=f"presets (default {' '.join(DEMO_PRESETS)})")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: cores)")
    p.set_defaults(func=lambda a: (run_demo(a.out, quick=a.quick, seed=a.seed, frames=a.frames,
                                             presets=a.presets, workers=a.workers), 0)[1])  # fmt: skip
