"""``uavid3d evaluate``: score scale-recovery methods on a dataset in the canonical layout.

Protocol (DESIGN.md section 5, stored in ``protocol.json`` beside every result):

* the prediction is resized to the GT size with bilinear interpolation before scaling;
* the method scales it (``uavid3d.scaling``); an aligned disparity <= 0 becomes 1/max_depth;
* the scaled depth is clamped to the scene's depth range;
* metrics (``uavid3d.metrics.compute_metrics``) per frame on valid GT inside the depth range,
  then the mean over the frames of a scene;
* a frame a method cannot scale is counted (``n_failed``) and left out of that method's means;
  a frame scaled by a fallback is counted (``n_fallback``) with the fallback's name.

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
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError

__all__ = ["protocol", "Predictions", "iter_frames", "evaluate", "format_table",
           "register"]  # fmt: skip

TABLE_KEYS = ("abs_rel", "sq_rel", "rmse", "log_rmse", "delta1", "delta2", "delta3",
              "fine_delta1", "fine_delta2", "fine_delta3")  # fmt: skip
TABLE_HEAD = ("AbsRel", "SqRel", "RMSE", "LogRMSE", "d1", "d2", "d3", "fd1", "fd2", "fd3")
OFFLINE = ("reference-lsq", "reference-median")


def protocol() -> dict:
    """The benchmark protocol as recorded with every result."""
    from . import PROTOCOL_VERSION
    from .scaling import DISPARITY_POLICY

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
    }


# -- predictions -------------------------------------------------------------------------------
class Predictions:
    """A prediction folder: ``root/<frame_id>.npy`` or ``root/<scene>/<frame_id>.npy``."""

    def __init__(self, root, kind: str | None = None):
        from .scaling import PRED_KINDS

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
        try:
            a = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise InputError(f"{path}: unreadable prediction ({e})") from None
        a = np.squeeze(a)
        if a.ndim != 2:
            raise InputError(f"{path}: prediction must be (H, W), got {a.shape}")
        return a.astype(np.float32, copy=False)


def resize_prediction(pred: np.ndarray, shape) -> np.ndarray:
    """Bilinear resize to (H, W) (the protocol's first step); no-op at the right size."""
    H, W = shape
    if pred.shape == (H, W):
        return pred
    return cv2.resize(pred, (W, H), interpolation=cv2.INTER_LINEAR)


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
    all_scenes = open_scenes(data)
    chosen = [s for s in all_scenes if not scenes or s.scene_id in scenes]
    if scenes and len(chosen) != len(set(scenes)):
        known = [s.scene_id for s in all_scenes]
        raise InputError(f"{data}: scenes {sorted(set(scenes) - set(known))} not in {known}")
    for sc in chosen:
        n = 0
        for rec in sorted(sc.frames, key=lambda r: (r.sequence, r.index)):
            p = pred.path(sc.scene_id, rec.frame_id)
            if p is None:
                if missing is not None:
                    missing.append((sc.scene_id, rec.frame_id))
                continue
            gt = sc.load_depth(rec.frame_id)
            yield FrameItem(sc, rec, gt, resize_prediction(pred.load(p), gt.shape))
            n += 1
            if max_frames and n >= max_frames:
                break


# -- evaluation --------------------------------------------------------------------------------
def _build_methods(specs, calibration):
    import dataclasses

    from .scaling import get_method, parse_method_spec
    from .scaling.base import _REGISTRY, _load_all

    _load_all()
    out = []
    for spec in specs:
        name, params = parse_method_spec(spec)
        if name in _REGISTRY:
            fields = {f.name for f in dataclasses.fields(_REGISTRY[name])}
            if "calibration" in fields and "calibration" not in params and calibration:
                params["calibration"] = calibration
        out.append((spec, get_method(name, **params)))
    return out


def _needs_tiles(method) -> bool:
    from .scaling.tandepth import TanDepth
    from .scaling.temporal import Temporal

    if isinstance(method, Temporal):
        return _needs_tiles(method._base)
    return isinstance(method, TanDepth)


def _error_map(depth, gt, lo, hi, vmax=0.2) -> np.ndarray:
    valid = np.isfinite(gt) & (gt >= lo) & (gt <= hi) & (gt > 0)
    err = np.where(valid, np.abs(depth - gt) / np.where(valid, gt, 1), 0)
    img = cv2.applyColorMap(np.uint8(np.clip(err / vmax, 0, 1) * 255), cv2.COLORMAP_INFERNO)
    img[~valid] = 0
    cv2.putText(img, f"AbsRel 0..{vmax}  mean {err[valid].mean() if valid.any() else 0:.3f}",
                (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
    return img


def evaluate(data, pred, methods: list[str], out, *, calibration=None, scenes=None,
             max_frames: int | None = None, error_maps: int = 3, gdem_cache=None,
             pred_kind: str | None = None, command: list[str] | None = None,
             agl_source: str = "frames", progress: bool = False) -> dict:  # fmt: skip
    """Run ``methods`` (registry names or ``name:key=value,...`` specs) on every frame of the
    dataset ``data`` with predictions in ``pred``; write the outputs to ``out`` (module
    docstring) and return the summary (scene -> method -> metrics and counts).

    ``agl_source``: ``"frames"`` uses ``agl_m`` of frames.csv (exact in the synthetic world);
    ``"gdem"`` uses the camera's absolute height minus the GDEM below it (paper: AGL "computed
    based on the true MSL altitude and a DEM"), what an online system has."""
    if agl_source not in ("frames", "gdem"):
        raise InputError(f"agl source must be 'frames' or 'gdem', got {agl_source!r}")
    from .versions import versions
    from .gdem import prepare_scene
    from .metrics import aggregate, compute_metrics
    from .scaling import Frame, load_calibration
    from .store import atomic_write_bytes, atomic_write_json

    if not methods:
        raise InputError("no methods given")
    out = Path(out)
    preds = Predictions(pred, kind=pred_kind)
    cal = load_calibration(calibration) if calibration else None
    built = _build_methods(methods, cal)
    labels = [lab for lab, _ in built]
    if len(set(labels)) != len(labels):
        raise InputError(f"methods given twice: {labels}")
    rows, per = [], {}
    missing: list = []
    warnings: list[str] = []
    tiles_by_scene: dict = {}
    need_tiles = agl_source == "gdem" or any(_needs_tiles(m) for _, m in built)
    maps_done: dict = {}
    last_scene = None
    n_no_gt = 0
    for item in iter_frames(data, preds, scenes=scenes, max_frames=max_frames, missing=missing):
        sc, rec = item.scene, item.record
        sid = sc.scene_id
        if sid != last_scene:
            last_scene = sid
            for _, m in built:
                m.reset()
            if need_tiles and sid not in tiles_by_scene:
                try:
                    tiles_by_scene[sid] = prepare_scene(sc, cache_dir=gdem_cache)
                except InputError as e:
                    tiles_by_scene[sid] = None
                    warnings.append(f"{sid}: no GDEM tiles ({e}); TanDepth uses its fallback")
                    print(f"warning: {warnings[-1]}", file=sys.stderr)
            if progress:
                print(f"[{sid}]", file=sys.stderr)
        lo, hi = sc.meta.depth_range
        if not np.any((item.gt >= lo) & (item.gt <= hi)):
            n_no_gt += 1
            continue
        agl = rec.agl_m if agl_source == "frames" else float("nan")
        frame = Frame(rec.camera, rec.cam_from_world, agl=agl, depth_range=(lo, hi),
                      gt_depth=item.gt, tiles=tiles_by_scene.get(sid), frame_id=rec.frame_id,
                      sequence=rec.sequence, index=rec.index, kind=preds.kind)  # fmt: skip
        for label, m in built:
            t0 = time.perf_counter()
            res = m.recover(item.rel, frame)
            dt = (time.perf_counter() - t0) * 1e3
            row = {"scene": sid, "frame_id": rec.frame_id, "method": label, "ok": res.ok,
                   "scale": res.scale, "shift": res.shift, "n_anchors": res.n_anchors,
                   "fallback": res.fallback or "", "reason": res.reason, "ms": round(dt, 2)}  # fmt: skip
            if res.ok:
                depth = np.clip(res.depth, lo, hi)
                row.update(compute_metrics(depth, item.gt, min_depth=lo, max_depth=hi))
                k = (sid, label)
                if maps_done.get(k, 0) < error_maps:
                    maps_done[k] = maps_done.get(k, 0) + 1
                    ok, buf = cv2.imencode(".png", _error_map(depth, item.gt, lo, hi))
                    atomic_write_bytes(out / "error_maps" / sid / f"{rec.frame_id}__{label.replace(':', '_').replace('/', '_')}.png",
                                       buf.tobytes())  # fmt: skip
            rows.append(row)
            per.setdefault(sid, {}).setdefault(label, []).append(row)
    if not rows:
        raise InputError(f"no frame of {data} has a prediction in {pred}")
    summary = {}
    for sid, by in per.items():
        summary[sid] = {}
        for label in labels:
            rs = by.get(label, [])
            good = [r for r in rs if r["ok"]]
            entry = aggregate(good) if good else {k: float("nan") for k in TABLE_KEYS}
            fbs: dict = {}
            for r in rs:
                if r["fallback"]:
                    fbs[r["fallback"]] = fbs.get(r["fallback"], 0) + 1
            entry.update({"n_frames": len(rs), "n_scaled": len(good),
                          "n_fallback": sum(fbs.values()), "n_failed": len(rs) - len(good),
                          "fallbacks": fbs,
                          "mean_anchors": float(np.mean([r["n_anchors"] for r in good])) if good else 0.0,
                          "mean_ms": float(np.mean([r["ms"] for r in rs])) if rs else 0.0})  # fmt: skip
            summary[sid][label] = entry
    # -- write
    cols = ["scene", "frame_id", "method", "ok", "scale", "shift", "n_anchors", "fallback",
            "reason", "ms", *TABLE_KEYS, "n_pixels"]  # fmt: skip
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    atomic_write_bytes(out / "per_frame.csv", buf.getvalue().encode())
    atomic_write_json(out / "summary.json", _jsonable(summary))
    record = {"protocol": protocol(), "command": command if command is not None else sys.argv,
              "data": str(Path(data).resolve()), "pred": str(Path(pred).resolve()),
              "pred_kind": preds.kind, "scenes": sorted(summary), "max_frames": max_frames,
              "agl_source": agl_source,
              "methods": {lab: {"name": m.name, "params": _jsonable(m.params())}
                          for lab, m in built},
              "calibration": cal.record if cal else None,
              "calibration_path": cal.source if cal else None,
              "gdem_tiles": {s: (str(t.root) if t is not None else None)
                             for s, t in tiles_by_scene.items()},
              "frames_without_prediction": len(missing), "frames_without_gt_in_range": n_no_gt,
              "warnings": warnings, "versions": versions()}  # fmt: skip
    atomic_write_json(out / "protocol.json", record)
    table = format_table(summary, labels, depth_ranges={
        s.scene_id: s.meta.depth_range for s in open_scenes(data)})  # fmt: skip
    atomic_write_bytes(out / "table.md", table.encode())
    return summary


def open_scenes(data) -> list:
    """The scenes of ``data``: a dataset root (``dataset.json``) or one published scene folder
    (``scene.json`` + ``MANIFEST.json``)."""
    from .store import read_dataset, read_scene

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
    the frames scaled / fallbacks per row."""
    from .metrics import LOWER_IS_BETTER

    head = ["Scene", "Scaling", *TABLE_HEAD, "scaled", "fallback"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for sid, by in summary.items():
        online = [lab for lab in labels if lab.split(":")[0] not in OFFLINE]
        best = {}
        for k in TABLE_KEYS:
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
            offline = lab.split(":")[0] in OFFLINE
            cells = []
            for k in TABLE_KEYS:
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
                                            str(e["n_fallback"])]) + " |")  # fmt: skip
    return "\n".join(lines) + "\n"


# -- CLI ---------------------------------------------------------------------------------------
def command_line(a, name: str) -> list[str]:
    """The exact command that reproduces a run, rebuilt from the parsed arguments (so it is
    right however the CLI was entered: console script, ``python -m`` or ``cli.main(argv)``)."""
    cmd = ["uavid3d", name]
    for k, v in sorted(vars(a).items()):
        if k in ("func", "command") or v is None or v is False:
            continue
        opt = "--" + k.replace("_", "-")
        if v is True:
            cmd.append(opt)
        elif isinstance(v, (list, tuple)):
            cmd += [opt, *map(str, v)]
        else:
            cmd += [opt, str(v)]
    return cmd


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="score scale-recovery methods on a dataset",
                       description="Evaluate scale recovery (reference-lsq, fixed, camera-height, "
                       "tandepth, ...) on a dataset in the canonical layout with the benchmark "
                       "protocol; writes per_frame.csv, summary.json, protocol.json, table.md "
                       "and error maps.")  # fmt: skip
    p.add_argument(
        "--data", required=True, help="GT dataset root (dataset.json) or one scene folder"
    )
    p.add_argument("--pred", required=True, help="prediction folder (<frame_id>.npy)")
    p.add_argument(
        "--methods",
        nargs="+",
        required=True,
        help="method names or specs name:key=value,... (e.g. tandepth:csf.size=full)",
    )
    p.add_argument("--out", required=True, help="results folder")
    p.add_argument("--calibration", help="calib.json from `uavid3d calibrate` (fixed, and the "
                   "CSF rough scaling of camera-height and tandepth)")  # fmt: skip
    p.add_argument("--scenes", nargs="+", help="only these scene ids")
    p.add_argument("--max-frames", type=int, help="at most this many frames per scene")
    p.add_argument("--error-maps", type=int, default=3, help="error-map PNGs per scene and method")
    p.add_argument("--gdem-cache", help="where GeoTIFFs are prepared on first use "
                   "(default ~/.cache/uavid3d/gdem)")  # fmt: skip
    p.add_argument("--pred-kind", choices=("relative-disparity", "relative-depth", "metric-depth"))
    p.add_argument("--agl", choices=("frames", "gdem"), default="frames",
                   help="AGL from frames.csv agl_m (default) or camera height minus the GDEM")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="do not print the table")
    p.set_defaults(func=_main)


def _main(a) -> int:
    summary = evaluate(a.data, a.pred, a.methods, a.out, calibration=a.calibration,
                       scenes=a.scenes, max_frames=a.max_frames, error_maps=a.error_maps,
                       gdem_cache=a.gdem_cache, pred_kind=a.pred_kind,
                       command=command_line(a, "evaluate"), agl_source=a.agl,
                       progress=not a.quiet)  # fmt: skip
    if not a.quiet:
        print((Path(a.out) / "table.md").read_text(), end="")
        print(
            f"protocol {protocol()['version']}: resize bilinear -> scale -> "
            f"{protocol()['nonpositive_disparity']} -> clamp to range; results in {a.out}"
        )
    return 0 if summary else 1
