"""``uavid3d evaluate``: score scale-recovery methods on a dataset in the canonical layout.

Protocol (docs/protocol.md, stored in ``protocol.json`` beside every result):

* the prediction is resized to the GT size with bilinear interpolation before scaling;
* the method scales it (``uavid3d.scaling``); an aligned disparity <= 0 becomes 1/max_depth;
* the scaled depth is clamped to the scene's depth range;
* metrics (``uavid3d.metrics.compute_metrics``) per frame on valid GT inside the depth range,
  then the mean over the frames of a scene;
* a frame a method cannot scale is counted (``n_failed``) and left out of that method's means;
  a frame scaled by a fallback is counted (``n_fallback``) with the fallback's name; the frames
  the method scaled itself are ``n_own`` (share ``own_share``), and ``own`` holds the metrics
  over those frames alone (the default metrics are over every scaled frame, as deployed).

Outputs in ``--out``: ``per_frame.csv``, ``summary.json`` (scene -> method -> metric -> value,
with ``n_frames``, ``n_scaled``, ``n_fallback``, ``n_failed``), ``protocol.json`` (protocol,
exact command, methods and their parameters, calibration, data and versions), ``table.md`` (the
layout of the paper's Table I, also printed) and ``error_maps/`` (AbsRel maps of a few frames).

Predictions: ``PRED_DIR/<frame_id>.npy`` or ``PRED_DIR/<scene>/<frame_id>.npy`` (float32, any
size); their kind (``relative-disparity`` by default) from ``--pred-kind`` or a
``prediction.json``/``model.json``/``meta.json`` in PRED_DIR with a ``kind`` key.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..metrics import resize_prediction

__all__ = ["protocol", "Predictions", "iter_frames", "plan_frames", "evaluate", "format_table", "tables_text",
           "open_scenes", "TABLE_LABELS"]  # fmt: skip

log = logging.getLogger(__name__)

# Column heads of table.md (ASCII, as printed on a terminal), per metric key.
TABLE_LABELS = {"abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE", "log_rmse": "LogRMSE",
                "delta1": "d1", "delta2": "d2", "delta3": "d3",
                "fine_delta1": "fd1", "fine_delta2": "fd2", "fine_delta3": "fd3"}  # fmt: skip


def protocol() -> dict:
    """The benchmark protocol as recorded with every result."""
    from .. import PROTOCOL_VERSION
    from ..scaling import DISPARITY_POLICY

    return {
        "version": PROTOCOL_VERSION,
        "resize": "prediction resized to the GT size before scaling: bilinear "
        "(cv2.INTER_LINEAR, pixel centres aligned)",
        "nonpositive_disparity": DISPARITY_POLICY,
        "clamp": "scaled depth clamped to the scene depth range after scaling",
        "metrics": "per frame on valid GT pixels (finite, > 0) inside the scene depth range; "
        "scene value = mean over frames",
        "fine_thresholds": "fine_deltaT: max(D/D*, D*/D) < 1.025^T",
        "unscaled_frames": "a frame a method cannot scale is counted in n_failed and left out of "
        "that method's means; frames scaled by a fallback are counted in n_fallback",
        "own_frames": "n_own / own_share: frames the method scaled itself (no fallback); "
        "metrics over all scaled frames (as deployed), and over the own frames under 'own'",
    }


# -- predictions -------------------------------------------------------------------------------
class Predictions:
    """A prediction folder: ``root/<frame_id>.npy`` or ``root/<scene>/<frame_id>.npy``."""

    def __init__(self, root, kind: str | None = None):
        from ..scaling import PRED_KINDS

        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"{self.root}: prediction folder not found")
        declared = None
        for name in ("prediction.json", "model.json", "meta.json"):
            p = self.root / name
            if p.exists():
                try:
                    declared = json.loads(p.read_text()).get("kind")
                except json.JSONDecodeError as e:
                    raise InputError(f"{p}: not valid JSON ({e})") from None
                break
        self.kind = kind or declared or "relative-disparity"
        if self.kind not in PRED_KINDS:
            raise InputError(f"prediction kind {self.kind!r} is not one of {PRED_KINDS}")

    def path(self, scene_id: str, frame_id: str) -> Path | None:
        for p in (self.root / scene_id / f"{frame_id}.npy", self.root / f"{frame_id}.npy"):
            if p.exists():
                return p
        return None

    def load(self, path: Path) -> np.ndarray:
        _check_npy_header(path)
        try:
            a = np.load(path, allow_pickle=False)
        except (OSError, ValueError, MemoryError) as e:
            raise InputError(f"{path}: unreadable prediction ({type(e).__name__}: {e})") from None
        a = np.squeeze(a)
        if a.ndim != 2:
            raise InputError(f"{path}: prediction must be (H, W), got {a.shape}")
        return a.astype(np.float32, copy=False)


def _check_npy_header(path: Path) -> None:
    """Before any allocation: a real ``.npy`` whose header's shape fits in the file (a forged
    header would ask for tens of GiB) and whose dtype is real numbers (complex values would
    lose their imaginary part in the float32 cast)."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(f)
            offset = f.tell()
        size = Path(path).stat().st_size
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: unreadable prediction ({type(e).__name__}: {e})") from None
    if dtype.kind not in "fiub":
        raise InputError(f"{path}: prediction dtype is {dtype}; must be real numbers (float32)"
                         + (", not complex" if dtype.kind == "c" else ""))  # fmt: skip
    need = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
    if need > size - offset:
        raise InputError(f"{path}: the .npy header claims shape {shape} ({need / 2**30:.1f} GiB of "
                         f"{dtype}) but the file holds {size - offset} bytes of data (truncated or forged)")  # fmt: skip


@dataclass
class FrameItem:
    scene: object
    record: object
    gt: np.ndarray
    rel: np.ndarray  # resized to the GT size


def iter_frames(data, pred: Predictions, *, scenes=None, max_frames=None,
                missing: list | None = None) -> Iterator[FrameItem]:  # fmt: skip
    """Frames with a prediction, in (scene, sequence, index) order. Frames without one are
    appended to ``missing`` (scene, frame_id)."""
    for sc, recs in plan_frames(data, pred, scenes=scenes, max_frames=max_frames,
                                missing=missing):  # fmt: skip
        for rec, p in recs:
            gt = sc.load_depth(rec.frame_id)
            yield FrameItem(sc, rec, gt, resize_prediction(pred.load(p), gt.shape))


def plan_frames(data, pred: Predictions, *, scenes=None, max_frames=None,
                missing: list | None = None) -> list:  # fmt: skip
    """``[(scene, [(record, prediction path), ...])]``: the frames :func:`iter_frames` yields,
    in its order, without loading them."""
    all_scenes = open_scenes(data)
    chosen = [s for s in all_scenes if not scenes or s.scene_id in scenes]
    if scenes and len(chosen) != len(set(scenes)):
        known = [s.scene_id for s in all_scenes]
        raise InputError(f"{data}: scenes {sorted(set(scenes) - set(known))} not in {known}")
    out = []
    for sc in chosen:
        recs = []
        for rec in sorted(sc.frames, key=lambda r: (r.sequence, r.index)):
            p = pred.path(sc.scene_id, rec.frame_id)
            if p is None:
                if missing is not None:
                    missing.append((sc.scene_id, rec.frame_id))
                continue
            recs.append((rec, p))
            if max_frames and len(recs) >= max_frames:
                break
        out.append((sc, recs))
    return out


# -- evaluation --------------------------------------------------------------------------------
def _build_methods(specs, calibration) -> list[tuple[str, object]]:
    """``[(label, method)]``; the calibration goes to every method that needs one and was not
    given its own. A ``(label, method)`` pair is taken as it is."""
    from ..scaling import get_method, method_info, parse_method_spec

    out = []
    for spec in specs:
        if isinstance(spec, tuple):  # (label, Method): built by the caller (submissions)
            out.append(spec)
            continue
        name, params = parse_method_spec(spec)
        if calibration and "calibration" not in params and method_info(name).needs_calibration:
            params["calibration"] = calibration
        out.append((spec, get_method(name, **params)))
    return out


def _error_map(depth, gt, lo, hi, vmax=0.2) -> np.ndarray:
    valid = np.isfinite(gt) & (gt >= lo) & (gt <= hi) & (gt > 0)
    err = np.where(valid, np.abs(depth - gt) / np.where(valid, gt, 1), 0)
    img = cv2.applyColorMap(np.uint8(np.clip(err / vmax, 0, 1) * 255), cv2.COLORMAP_INFERNO)
    img[~valid] = 0
    cv2.putText(img, f"AbsRel 0..{vmax}  mean {err[valid].mean() if valid.any() else 0:.3f}",
                (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
    return img


@dataclass
class _Run:
    """What one evaluation collects while it walks the frames."""

    out: Path | None  # None: error maps are kept in ``maps`` (a worker's chunk)
    error_maps: int
    rows: list = field(default_factory=list)
    maps: list = field(default_factory=list)  # (scene, label, file name, png bytes)
    per: dict = field(default_factory=dict)  # scene -> label -> rows
    missing: list = field(default_factory=list)  # (scene, frame_id) without a prediction
    warnings: list = field(default_factory=list)
    tiles: dict = field(default_factory=dict)  # scene -> its GDEM TileStore (None: none)
    maps_done: dict = field(default_factory=dict)
    n_no_gt: int = 0


def _start_scene(run: _Run, sc, built, *, need_tiles: bool, gdem_cache, progress: bool,
                 gdem_config=None) -> None:  # fmt: skip
    """A new scene: methods forget their state; its GDEM tiles are prepared if needed."""
    from ..geo.prepare import prepare_scene

    sid = sc.scene_id
    for _, m in built:
        m.reset()
    if need_tiles and sid not in run.tiles:
        try:
            run.tiles[sid] = prepare_scene(sc, cache_dir=gdem_cache, config=gdem_config)
        except InputError as e:
            run.tiles[sid] = None
            run.warnings.append(f"{sid}: no GDEM tiles ({e}); TanDepth uses its fallback")
            log.warning("warning: %s", run.warnings[-1])
    if progress:
        log.info("[%s]", sid)


def _score_frame(run: _Run, item: FrameItem, built, *, kind: str, agl_source: str) -> None:
    """Every method on one frame: a per-frame row each, and its first error maps."""
    from ..metrics import FrameScorer
    from ..scaling.base import Frame, frame_valid_gt
    from .evaluate_workers import FrameTiles

    sc, rec = item.scene, item.record
    tiles = run.tiles.get(sc.scene_id)
    lo, hi = sc.meta.depth_range
    agl = rec.agl_m if agl_source == "frames" else float("nan")
    frame = Frame(rec.camera, rec.cam_from_world, agl=agl, depth_range=(lo, hi),
                  gt_depth=item.gt, tiles=FrameTiles(tiles) if tiles is not None else None, frame_id=rec.frame_id,
                  sequence=rec.sequence, index=rec.index, kind=kind, views=sc,
                  semantic=sc.load_semantic(rec.frame_id))  # fmt: skip
    valid = frame_valid_gt(frame)  # once per frame, for the scorer and the reference-* methods
    if valid.n == 0:
        run.n_no_gt += 1
        return
    score = FrameScorer.of(valid)
    for label, m in built:
        row = _score_method(run, label, m, item, frame, score)
        run.rows.append(row)
        run.per.setdefault(sc.scene_id, {}).setdefault(label, []).append(row)


def _score_method(run: _Run, label: str, m, item: FrameItem, frame, score) -> dict:
    from ..store import atomic_write_bytes

    sid, rec = item.scene.scene_id, item.record
    lo, hi = frame.depth_range
    t0 = time.perf_counter()
    res = m.recover(item.rel, frame)
    dt = (time.perf_counter() - t0) * 1e3
    row = {"scene": sid, "frame_id": rec.frame_id, "method": label, "ok": res.ok,
           "scale": res.scale, "shift": res.shift, "n_anchors": res.n_anchors,
           "fallback": res.fallback or "", "reason": res.reason, "ms": round(dt, 2)}  # fmt: skip
    if res.ok:
        row.update(score(res.depth, clip=(lo, hi)))
        k = (sid, label)
        if run.maps_done.get(k, 0) < run.error_maps:
            run.maps_done[k] = run.maps_done.get(k, 0) + 1
            depth = np.clip(res.depth, lo, hi)
            ok, buf = cv2.imencode(".png", _error_map(depth, item.gt, lo, hi))
            name = f"{rec.frame_id}__{label.replace(':', '_').replace('/', '_')}.png"
            if run.out is None:
                run.maps.append((sid, label, name, buf.tobytes()))
            else:
                atomic_write_bytes(run.out / "error_maps" / sid / name, buf.tobytes())
    return row


def _summarise(per: dict, labels: list[str]) -> dict:
    """scene -> label -> mean metrics over the scaled frames, and the counts."""
    from ..metrics import METRIC_KEYS, aggregate

    summary = {}
    for sid, by in per.items():
        summary[sid] = {}
        for label in labels:
            rs = by.get(label, [])
            good = [r for r in rs if r["ok"]]
            entry = aggregate(good) if good else {k: float("nan") for k in METRIC_KEYS}
            own = [r for r in good if not r["fallback"]]
            fbs: dict = {}
            for r in rs:
                if r["fallback"]:
                    fbs[r["fallback"]] = fbs.get(r["fallback"], 0) + 1
            entry.update({"n_frames": len(rs), "n_scaled": len(good),
                          "n_fallback": sum(fbs.values()), "n_failed": len(rs) - len(good),
                          "fallbacks": fbs, "n_own": len(own),
                          "own_share": len(own) / len(rs) if rs else float("nan"),
                          "own": aggregate(own) if own else {k: float("nan") for k in METRIC_KEYS},
                          "mean_anchors": float(np.mean([r["n_anchors"] for r in good])) if good else 0.0,
                          "mean_ms": float(np.mean([r["ms"] for r in rs])) if rs else 0.0})  # fmt: skip
            summary[sid][label] = entry
    return summary


def _per_frame_csv(rows: list[dict]) -> bytes:
    from ..metrics import METRIC_KEYS

    cols = ["scene", "frame_id", "method", "ok", "scale", "shift", "n_anchors", "fallback",
            "reason", "ms", *METRIC_KEYS, "n_pixels"]  # fmt: skip
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    return buf.getvalue().encode()


def _record(run: _Run, summary, built, cal, *, data, pred, kind, max_frames, agl_source,
            command) -> dict:  # fmt: skip
    """``protocol.json``: how the numbers were made."""
    from ..versions import versions

    return {"protocol": protocol(), "command": command if command is not None else sys.argv,
            "data": str(Path(data).resolve()), "pred": str(Path(pred).resolve()),
            "pred_kind": kind, "scenes": sorted(summary), "max_frames": max_frames,
            "agl_source": agl_source,
            "methods": {lab: {"name": m.name, "params": _jsonable(m.params())}
                        for lab, m in built},
            "calibration": cal.record if cal else None,
            "calibration_path": cal.source if cal else None,
            "gdem_tiles": {s: (str(t.root) if t is not None else None)
                           for s, t in run.tiles.items()},
            "frames_without_prediction": len(run.missing), "frames_without_gt_in_range": run.n_no_gt,
            "warnings": run.warnings, "versions": versions()}  # fmt: skip


def evaluate(data, pred, methods: list[str], out, *, calibration=None, scenes=None,
             max_frames: int | None = None, error_maps: int = 3, gdem_cache=None,
             pred_kind: str | None = None, command: list[str] | None = None,
             agl_source: str = "frames", progress: bool = False, gdem_config=None,
             workers: int = 1) -> dict:  # fmt: skip
    """Run ``methods`` (registry names or ``name:key=value,...`` specs) on every frame of the
    dataset ``data`` with predictions in ``pred``; write the outputs to ``out`` (module
    docstring) and return the summary (scene -> method -> metrics and counts).

    ``agl_source``: ``"frames"`` uses ``agl_m`` of frames.csv (exact in the synthetic world);
    ``"gdem"`` uses the camera's absolute height minus the GDEM below it (paper: AGL "computed
    based on the true MSL altitude and a DEM"), what an online system has. ``progress`` logs
    each scene as it starts. ``gdem_config``: the :class:`~uavid3d.geo.prepare.PrepareConfig`
    of a GeoTIFF GDEM's preparation (default the paper's 0.05 pts/m^2; Table V varies it).
    ``workers`` > 1 scores the frames on that many processes
    (:mod:`uavid3d.bench.evaluate_workers`), with the outputs of one worker (timings aside)."""
    from ..scaling import load_calibration
    from ..store import atomic_write_bytes, atomic_write_json

    if agl_source not in ("frames", "gdem"):
        raise InputError(f"agl source must be 'frames' or 'gdem', got {agl_source!r}")
    if not methods:
        raise InputError("no methods given")
    run = _Run(Path(out), error_maps)
    preds = Predictions(pred, kind=pred_kind)
    cal = load_calibration(calibration) if calibration else None
    built = _build_methods(methods, cal)
    labels = [lab for lab, _ in built]
    if len(set(labels)) != len(labels):
        raise InputError(f"methods given twice: {labels}")
    need_tiles = agl_source == "gdem" or any(m.needs_tiles for _, m in built)
    def start(sc):
        _start_scene(run, sc, built, need_tiles=need_tiles, gdem_cache=gdem_cache,
                     progress=progress, gdem_config=gdem_config)  # fmt: skip

    if workers > 1:
        from .evaluate_workers import score_parallel

        plan = plan_frames(data, preds, scenes=scenes, max_frames=max_frames, missing=run.missing)
        plan = [(sc, [r.frame_id for r, _ in recs]) for sc, recs in plan if recs]
        score_parallel(run, plan, built, data=data, preds=preds, agl_source=agl_source,
                       workers=workers, start_scene=start)  # fmt: skip
    last_scene = None
    items = () if workers > 1 else iter_frames(data, preds, scenes=scenes, max_frames=max_frames,
                                                 missing=run.missing)  # fmt: skip
    for item in items:
        if item.scene.scene_id != last_scene:
            last_scene = item.scene.scene_id
            start(item.scene)
        _score_frame(run, item, built, kind=preds.kind, agl_source=agl_source)
    if not run.rows:
        raise InputError(f"no frame of {data} has a prediction in {pred}")
    summary = _summarise(run.per, labels)
    atomic_write_bytes(run.out / "per_frame.csv", _per_frame_csv(run.rows))
    atomic_write_json(run.out / "summary.json", _jsonable(summary))
    atomic_write_json(run.out / "protocol.json", _record(
        run, summary, built, cal, data=data, pred=pred, kind=preds.kind, max_frames=max_frames,
        agl_source=agl_source, command=command))  # fmt: skip
    table = tables_text(summary, labels, depth_ranges={
        s.scene_id: s.meta.depth_range for s in open_scenes(data)})  # fmt: skip
    atomic_write_bytes(run.out / "table.md", table.encode())
    return summary


def open_scenes(data) -> list:
    """The scenes of ``data``: a dataset root (``dataset.json``) or one published scene folder
    (``scene.json`` + ``MANIFEST.json``)."""
    from ..store import read_dataset, read_scene

    d = Path(data)
    if not (d / "dataset.json").exists() and (d / "scene.json").exists():
        return [read_scene(d)]
    return read_dataset(d)[1]


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (str, int, bool)) or o is None:
        return o
    return str(o)


def format_table(summary: dict, labels: list[str], *, depth_ranges: dict | None = None) -> str:
    """Markdown table in the layout of the paper's Table I: one block per scene, one row per
    method; the best online value of each column in bold, offline (reference) rows in italics;
    the frames scaled / fallbacks / scaled by the method itself ("own") per row."""
    from ..metrics import LOWER_IS_BETTER, METRIC_KEYS
    from ..scaling import is_offline

    head = ["Scene", "Scaling", *(TABLE_LABELS[k] for k in METRIC_KEYS), "scaled", "fallback", "own"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for sid, by in summary.items():
        online = [lab for lab in labels if not is_offline(lab)]
        best = {}
        for k in METRIC_KEYS:
            vals = [by[lab][k] for lab in online if lab in by and by[lab][k] is not None
                    and np.isfinite(by[lab][k])]  # fmt: skip
            if vals:
                best[k] = min(vals) if k in LOWER_IS_BETTER else max(vals)
        rng = (
            f" ({depth_ranges[sid][0]:g}-{depth_ranges[sid][1]:g} m)"
            if depth_ranges and sid in depth_ranges
            else ""
        )
        for i, lab in enumerate(labels):
            e = by.get(lab)
            if e is None:
                continue
            offline = is_offline(lab)
            cells = []
            for k in METRIC_KEYS:
                v = e[k]
                s = "n/a" if v is None or not np.isfinite(v) else f"{v:.3f}"
                if offline and s != "n/a":
                    s = f"*{s}*"
                elif k in best and s != "n/a" and abs(v - best[k]) < 5e-4 and len(online) > 1:
                    s = f"**{s}**"
                cells.append(s)
            scene_cell = f"{sid}{rng}" if i == 0 else ""
            lab_cell = f"*{lab}*" if offline else lab
            lines.append("| " + " | ".join([scene_cell, lab_cell, *cells,
                                            f"{e['n_scaled']}/{e['n_frames']}",
                                            str(e["n_fallback"]),
                                            f"{e.get('n_own', '-')}/{e['n_frames']}"]) + " |")  # fmt: skip
    return "\n".join(lines) + "\n"


def tables_text(summary: dict, labels: list[str], *, depth_ranges: dict | None = None) -> str:
    """``table.md``: :func:`format_table` over every scaled frame (as deployed), the same over
    each method's own frames (those it scaled without a fallback), and the protocol version."""
    from .. import PROTOCOL_VERSION

    own = {sid: {lab: {**e["own"], "n_scaled": e["n_own"], "n_frames": e["n_frames"],
                       "n_fallback": 0, "n_own": e["n_own"]} for lab, e in by.items()}
           for sid, by in summary.items()}  # fmt: skip
    return (format_table(summary, labels, depth_ranges=depth_ranges)
            + "\nOver each method's own frames (no fallback):\n\n"
            + format_table(own, labels, depth_ranges=depth_ranges)
            + f"\nProtocol {PROTOCOL_VERSION} (docs/protocol.md)\n")  # fmt: skip
