"""``uavid3d reproduce``: the paper's experiments on a dataset in the uavid3d layout, into one
report (``DIR/report.html`` and ``DIR/report.md``) with the paper's values beside ours.

Experiments (each one folder ``DIR/<experiment>/``, written atomically: computed into a hidden
temporary folder, its ``record.json`` written last, then renamed into place)::

    calibration      the fixed (s, t) of every model, on the calibration scene (bench.calibrate)
    table-1          Reference / Fixed / Camera height / TanDepth and our variants, every model
                     (+ ``none`` for metric-depth predictions: Table IV's None*)
    table-2-flow     flow-triangulation, tandepth-flow without and with CSF (the first model)
    table-3-ground   TanDepth without ground filter and with the semantic ground (first model)
    table-5-<d>      TanDepth with the GDEM prepared at density <d> (original, 0.005, 0.5; the
                     0.05 row is table-1's tandepth)
    csf-timing       the adapted CSF at full resolution vs 64x128 on the same frames, timed here
    fig-3            dataset analysis (coverage, AGL, min / median / max depth per frame)
    fig-6            error maps: TanDepth and camera height on one frame per scene

A folder whose ``record.json`` holds the key of its inputs (the experiment, the scenes'
manifests, the prediction files, the calibrations, the frame limit, the protocol version and the
source of the code that computes it, as the builder's records) is reused, so an interrupted or repeated run only computes what is missing or
changed. Tables are assembled from the folders by :mod:`.report_tables`, rendered by
:mod:`.report_html`; the figures are :mod:`.report_figures`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["Experiment", "EXPERIMENTS", "TABLE1_METHODS", "reproduce", "run_experiment", "Inputs"]

log = logging.getLogger(__name__)

TABLE1_METHODS = ("reference-lsq", "fixed", "camera-height", "tandepth", "tandepth-fast",
                  "tandepth-detrend", "tandepth-robust", "camera-height-detrend")  # fmt: skip
DENSITIES = ("original", 0.005, 0.05, 0.5)  # pts/m^2 of Table V; 0.05 is every other table's


@dataclass(frozen=True)
class Experiment:
    """One evaluation: ``methods`` on every model (``models="all"``) or on the first relative
    one (``"first"``, the paper's Depth Anything); ``metric_methods`` added for metric-depth
    predictions; ``density`` of the GDEM preparation (None: the default 0.05)."""

    name: str
    methods: tuple[str, ...]
    models: str = "all"
    metric_methods: tuple[str, ...] = ()
    density: float | str | None = None


EXPERIMENTS = (
    Experiment("table-1", TABLE1_METHODS, "all", metric_methods=("none",)),
    Experiment("table-2-flow", ("flow-triangulation", "tandepth-flow:use_csf=false", "tandepth-flow"), "first"),
    Experiment("table-3-ground", ("tandepth:use_csf=false", "tandepth:semantic=true"), "first"),
    *(Experiment(f"table-5-{d}", ("tandepth",), "first", density=d) for d in DENSITIES if d != 0.05),
)  # fmt: skip


@dataclass
class Inputs:
    """What every experiment reads: the dataset, the prediction folders by model name (with
    their kinds), the calibration scene, the frame limit and the GDEM cache."""

    data: Path
    preds: dict  # model -> Predictions
    calibration_scene: str
    max_frames: int | None
    gdem_cache: Path
    digest: dict
    workers: int = 1  # evaluation processes (timings aside, the results do not depend on it)

    @property
    def first(self) -> str:
        rel = [m for m, p in self.preds.items() if p.kind != "metric-depth"]
        return (rel or list(self.preds))[0]

    def models(self, exp: Experiment) -> list[str]:
        return list(self.preds) if exp.models == "all" else [self.first]


def _code(*modules: str) -> str:
    """The code part of a key: the source of ``modules`` and of every uavid3d module they
    import (:func:`uavid3d.records.code_hash`), so that a changed method reruns its tables."""
    from ..records import code_hash, imported_modules

    return code_hash(imported_modules(*modules))[:16]


def _sha(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _pred_digest(p) -> dict:
    """Names, sizes and mtimes of a prediction folder's arrays (a stat per file, no reading)."""
    files = sorted(Path(d) / f for d, _, fs in os.walk(p.root, followlinks=True) for f in fs if f.endswith(".npy"))
    st = [f.stat() for f in files]
    return {"root": str(p.root.resolve()), "kind": p.kind, "n": len(files),
            "names": _sha([str(f.relative_to(p.root)) for f in files]),
            "bytes": sum(s.st_size for s in st), "mtime_ns": max((s.st_mtime_ns for s in st), default=0)}  # fmt: skip


def _inputs(data, preds, out: Path, calibration_scene, max_frames) -> Inputs:
    from .. import PROTOCOL_VERSION, __version__
    from .evaluate import Predictions, open_scenes

    scenes = open_scenes(data)
    if not scenes:
        raise InputError(f"{data}: the dataset has no scenes")
    if not preds:
        raise InputError("no prediction folder given (--pred MODEL_DIR ...)")
    by_name = {}
    for p in preds:
        name = Path(p).resolve().name
        if name in by_name:
            raise InputError(f"two prediction folders are named {name!r}; a model's name is its folder's")
        by_name[name] = Predictions(p)
    ids = [s.scene_id for s in scenes]
    cal = calibration_scene or ids[0]
    if cal not in ids:
        raise InputError(f"calibration scene {cal!r} is not in {data} (scenes: {ids})")
    manifests = {s.scene_id: hashlib.sha256((s.dir / "MANIFEST.json").read_bytes()).hexdigest()[:16]
                 for s in scenes}  # fmt: skip
    digest = {"data": str(Path(data).resolve()), "manifests": manifests,
              "preds": {m: _pred_digest(p) for m, p in by_name.items()}, "calibration_scene": cal,
              "max_frames": max_frames, "protocol": PROTOCOL_VERSION, "uavid3d": __version__}  # fmt: skip
    return Inputs(Path(data), by_name, cal, max_frames, out / "gdem-cache", digest)


def run_experiment(out: Path, name: str, key_inputs: dict, fn: Callable[[Path], dict | None]) -> bool:
    """``fn(tmp)`` writes the experiment into a temporary folder that then becomes
    ``out/name``, unless ``out/name/record.json`` already holds the key of ``key_inputs``.
    Returns True when it ran."""
    from ..store import atomic_write_json

    d, key = out / name, _sha(key_inputs)
    rec = d / "record.json"
    if rec.exists():
        try:
            if json.loads(rec.read_text()).get("key") == key:
                log.info("%s: done before (key %s), reused", name, key)
                return False
        except json.JSONDecodeError:
            pass
    tmp = out / f".{name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    log.info("%s: running", name)
    t0 = time.perf_counter()
    extra = fn(tmp) or {}
    atomic_write_json(tmp / "record.json", {"key": key, "experiment": name, "inputs": key_inputs,
                                            "seconds": round(time.perf_counter() - t0, 2),
                                            "date": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra})  # fmt: skip
    if d.exists():
        shutil.rmtree(d)
    os.replace(tmp, d)
    return True


# -- the experiments ---------------------------------------------------------------------------
def _calibrate_all(inp: Inputs, out: Path) -> dict[str, Path]:
    from .calibrate import calibrate

    def fn(tmp: Path):
        for m, p in inp.preds.items():
            calibrate(inp.data, p.root, tmp / f"{m}.json", scenes=[inp.calibration_scene],
                      max_frames=inp.max_frames, pred_kind=p.kind, command=["uavid3d", "reproduce"])  # fmt: skip

    run_experiment(out, "calibration", {**inp.digest, "code": _code("uavid3d.bench.calibrate")}, fn)
    return {m: out / "calibration" / f"{m}.json" for m in inp.preds}


def _cal_digest(cals: dict) -> dict:
    return {m: hashlib.sha256(Path(c).read_bytes()).hexdigest()[:16] for m, c in cals.items()}


def _evaluate_experiment(inp: Inputs, out: Path, exp: Experiment, cals: dict) -> None:
    from ..geo.prepare import PrepareConfig
    from .evaluate import evaluate

    models = inp.models(exp)
    cfg = PrepareConfig(density=exp.density) if exp.density is not None else None

    def fn(tmp: Path):
        for m in models:
            p = inp.preds[m]
            methods = list(exp.methods) + (list(exp.metric_methods) if p.kind == "metric-depth" else [])
            evaluate(inp.data, p.root, methods, tmp / m, calibration=cals[m], max_frames=inp.max_frames,
                     gdem_cache=inp.gdem_cache, pred_kind=p.kind, gdem_config=cfg, error_maps=1,
                     workers=inp.workers,
                     command=["uavid3d", "reproduce", "--experiment", exp.name])  # fmt: skip
        return {"models": models}

    key = {**inp.digest, "experiment": asdict(exp), "models": models, "code": _code("uavid3d.bench.evaluate"),
           "kinds": {m: inp.preds[m].kind for m in models},
           "calibrations": _cal_digest({m: cals[m] for m in models})}  # fmt: skip
    run_experiment(out, exp.name, key, fn)


def _csf_timing(inp: Inputs, out: Path, cals: dict, n_frames: int = 16) -> None:
    """The adapted CSF on the first model's predictions, full resolution (the paper's main
    results) vs 64x128 (its Discussion), timed one after the other on the same frames."""
    from ..ground import CSF_FAST, CSFParams, GroundError, csf_ground_mask
    from ..scaling import load_calibration
    from ..scaling.base import to_disparity
    from ..store import atomic_write_json
    from .evaluate import iter_frames

    model = inp.first
    cal = cals[model]

    def fn(tmp: Path):
        c = load_calibration(cal)
        p = inp.preds[model]
        per_scene = max(1, -(-n_frames // max(1, len(inp.digest["manifests"]))))
        rows = []
        for item in iter_frames(inp.data, p, max_frames=per_scene):
            rec, rel = item.record, to_disparity(item.rel, p.kind)
            row = {"scene": item.scene.scene_id, "frame_id": rec.frame_id}
            # The paper's Discussion speed-up is the resolution alone; CSF_FAST also bounds the
            # cloth (protocol 1.2), timed beside it.
            for label, params in (("full", CSFParams()), ("64x128", CSFParams(size=(64, 128))),
                                  ("64x128-bounded", CSF_FAST)):  # fmt: skip
                t0 = time.perf_counter()
                try:
                    g = csf_ground_mask(rel, rec.camera, rec.cam_from_world, rec.agl_m, s_bar=c.scale,
                                        t_bar=c.shift, params=params, max_depth=item.scene.meta.depth_range[1])  # fmt: skip
                    row[f"{label}_ground_share"] = float(g.mask.mean())
                except GroundError as e:
                    row[f"{label}_error"] = str(e)
                row[f"{label}_ms"] = round((time.perf_counter() - t0) * 1e3, 2)
            rows.append(row)
            if len(rows) >= n_frames:
                break
        summary = {k: float(np.median([r[f"{k}_ms"] for r in rows])) for k in ("full", "64x128", "64x128-bounded")} if rows else {}
        atomic_write_json(tmp / "timing.json", {"model": model, "frames": rows, "median_ms": summary,
                                                "size": [int(v) for v in item.gt.shape] if rows else None,
                                                "cpu": os.cpu_count()})  # fmt: skip

    run_experiment(out, "csf-timing", {**inp.digest, "model": model, "n_frames": n_frames,
                                       "code": _code("uavid3d.ground", "uavid3d.bench.evaluate"),
                                       "calibration": _cal_digest({model: cal})}, fn)  # fmt: skip


def _figures(inp: Inputs, out: Path, cals: dict) -> None:
    from . import report_figures

    code = _code("uavid3d.bench.report_figures")
    run_experiment(out, "fig-3", {"figure": 3, "data": inp.digest["data"], "manifests": inp.digest["manifests"],
                                  "code": code},
                   lambda tmp: report_figures.dataset_analysis(inp.data, tmp))  # fmt: skip
    model = inp.first
    run_experiment(out, "fig-6", {**inp.digest, "figure": 6, "model": model, "code": code,
                                  "calibration": _cal_digest({model: cals[model]})},
                   lambda tmp: report_figures.error_maps(inp.data, inp.preds[model], cals[model], tmp,
                                                         gdem_cache=inp.gdem_cache))  # fmt: skip


def reproduce(data, preds, out, *, calibration_scene: str | None = None, max_frames: int | None = None,
              title: str | None = None, sections: list[tuple[str, str]] | None = None,
              workers: int = 1) -> Path:  # fmt: skip
    """Run every experiment (module docstring) on the dataset ``data`` with the prediction
    folders ``preds`` (a model per folder, named by it) into ``out``; write ``out/report.html``
    and ``out/report.md`` and return the HTML's path. ``calibration_scene``: the scene ``fixed``
    and the CSF's rough scaling are calibrated on (default the first; the paper calibrates on
    UAVid Germany); ``max_frames`` per scene; ``sections``: extra (title, HTML) sections of the
    report (the demo's QA of the built scenes), or a function returning them, called once the
    experiments are done (the demo's timings, its whole run included); ``workers``: processes
    per evaluation."""
    from . import report_html
    from .report_tables import build_tables

    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    inp = _inputs(data, preds, out, calibration_scene, max_frames)
    inp.workers = max(1, int(workers))
    cals = _calibrate_all(inp, out)
    for exp in EXPERIMENTS:
        _evaluate_experiment(inp, out, exp, cals)
    _csf_timing(inp, out, cals)
    _figures(inp, out, cals)
    tables = build_tables(out, inp)
    wall = round(time.perf_counter() - t0, 1)
    if callable(sections):
        sections = sections()
    return report_html.write(out, tables, inp, title=title, sections=sections or [], wall_s=wall)
