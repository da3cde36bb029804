"""The demo's report: the reproduction report (:func:`uavid3d.bench.reproduce.reproduce`:
Tables I-V with the paper's values beside, Fig. 3, Fig. 6, the CSF timing, the QA of the built
scenes) run on the demo's built scenes, plus the demo's own sections (the QA images, timings,
build stages and the evaluations behind the leaderboard), as ``<out>/report.html`` and
``<out>/report.md``. The experiments live in ``<out>/reproduce/`` and are reused on a rerun."""

from __future__ import annotations

import html
import json
import shutil
import time
from pathlib import Path

from ..bench.report_html import img

__all__ = ["write_report"]


def _timings_table(timings: dict) -> str:
    rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{v}</td></tr>" for k, v in timings.items())
    return f"<table id='timings'><thead><tr><th>step</th><th>seconds</th></tr></thead><tbody>{rows}</tbody></table>"


def _sections(scene_dirs, results, build_info, timings) -> list[tuple[str, str]]:
    qa = "".join(f"<h3>{html.escape(s.name)}: {html.escape(png.stem)}</h3>{img(png, 900)}"
                 for s in scene_dirs for png in sorted(s.glob("qa/*.png")))  # fmt: skip
    evals = "".join(f"<li>{html.escape(m)} / {html.escape(sc)}: {html.escape(str(d))}</li>"
                    for m, by in results.items() for sc, d in by.items())  # fmt: skip
    stages = html.escape(json.dumps(build_info, indent=1, default=str)[:20000])
    return [("Built scenes: QA images", qa or "<p>none</p>"),
            ("Evaluations behind the leaderboard (leaderboard/)", f"<ul>{evals}</ul>"),
            ("Timings (s)", _timings_table(timings)), ("Build stages", f"<pre>{stages}</pre>")]  # fmt: skip


def write_report(out: Path, results, datasets, build_info, timings, *, raw: dict, models,
                 calibration_preset: str, max_frames: int | None = None, workers: int = 1,
                 t_start: float | None = None) -> Path:  # fmt: skip
    """Run the reproduction on the built scenes (``datasets``: preset -> scene folders) with the
    presets' simulated predictions (``raw``: preset -> synth folder), ``max_frames`` per scene,
    and write the report; its timings end with the paper experiments' and, given the demo's
    start ``t_start`` (``time.perf_counter``), the whole run's."""
    from ..bench.reproduce import reproduce
    from .synthetic import merge_predictions, merge_scenes

    out = Path(out)
    scene_dirs = [Path(s) for dirs in datasets.values() for s in dirs]
    inputs = out / "reproduce" / "inputs"
    data = merge_scenes(scene_dirs, inputs / "data")
    preds = merge_predictions({Path(s).name: {m: raw[p] / "predictions" / m for m in models}
                               for p, dirs in datasets.items() for s in dirs}, inputs / "pred")  # fmt: skip
    cal = next((Path(s).name for s in datasets.get(calibration_preset, [])), None)
    t0 = time.perf_counter()

    def sections():  # once the experiments are done: their time and the whole run's
        timings["report: paper experiments"] = round(time.perf_counter() - t0, 1)
        if t_start is not None:
            timings["whole demo"] = round(time.perf_counter() - t_start, 1)
        return _sections(scene_dirs, results, build_info, timings)

    rep = reproduce(data, preds, out / "reproduce", calibration_scene=cal, title="uavid3d demo report",
                    sections=sections, max_frames=max_frames, workers=workers)  # fmt: skip
    shutil.copyfile(rep.with_suffix(".md"), out / "report.md")
    path = out / "report.html"
    shutil.copyfile(rep, path)
    return path
