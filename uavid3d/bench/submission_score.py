"""Scoring a validated submission the way the benchmark protocol says (docs/protocol.md,
``leaderboard/protocol.yaml``): the benchmark, not the submitter, sets every method's
parameters and calibrates ``fixed`` and the CSF rough scaling on the submission's own ``val``
predictions (``uavid3d calibrate``), then scores its ``test`` frames (``uavid3d evaluate``).

The results folder is safe to point anywhere: it must be absent, empty, or one that an earlier
``submit evaluate`` wrote (it holds :data:`MARKER`); anything else is refused and never
touched. Everything is written into a temporary sibling and renamed into place only after the
scoring completed, so a failure (or a kill) leaves the previous complete result as it was.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["MARKER", "check_out", "score_submission"]

MARKER = ".uavid3d-submit-results"
_MARK = {"written_by": "uavid3d submit evaluate", "format": 1}
_PRED = {"val": "val-predictions"}  # the calibration split's folder; scored frames: predictions


def check_out(out) -> Path:
    """``out`` if it may receive results; else :class:`InputError` (one line, nothing touched)."""
    out = Path(out)
    if out.is_symlink():
        raise InputError(f"{out}: --out is a symbolic link; refused")
    if not out.exists():
        return out
    if not out.is_dir():
        raise InputError(f"{out}: --out is a file, not a results folder; refused, nothing changed")
    if not any(out.iterdir()):
        return out
    try:
        ok = json.loads((out / MARKER).read_text()) == _MARK
    except (OSError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"{out}: --out is a folder that `uavid3d submit evaluate` did not write "
                         f"(no {MARKER}); refused, nothing changed (give an absent or empty folder)")  # fmt: skip
    return out


def _publish(stage: Path, out: Path) -> None:
    """Rename the complete ``stage`` into place of ``out`` (absent, empty or an old result)."""
    if out.exists() and any(out.iterdir()):
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.replace(out, old / "r")
        os.replace(stage, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(stage, out)  # onto an empty folder too (POSIX rename)


def _calibrate(stage: Path, data_root, names, protocol, kind, splits_used):
    """The benchmark's calibration on the submission's val predictions, or None when no
    requested method needs one."""
    from ..scaling import method_info
    from .calibrate import calibrate

    need = [n for n in names if method_info(n).needs_calibration]
    if not need:
        return None
    if protocol.calibration_split not in splits_used:
        raise InputError(f"methods {need} need a calibration, which the benchmark computes on the "
                         f"{protocol.calibration_split!r} frames; {data_root} has no "
                         f"{protocol.calibration_split}/{protocol.score_split} frame lists")  # fmt: skip
    return calibrate(data_root, stage / _PRED["val"], stage / "calibration.json", pred_kind=kind,
                     command=["uavid3d submit evaluate (benchmark calibration)"])  # fmt: skip


def score_submission(submission, data_root, out, *, methods=None, split: str = "auto",
                     kind: str = "all", splits=None, limits=None, command=None, protocol=None,
                     gdem_cache=None) -> dict:  # fmt: skip
    """Validate, calibrate on val, score test; returns evaluate's summary. See
    :func:`uavid3d.bench.submission.evaluate_submission`."""
    from .protocol import load_protocol
    from .submission import DEFAULT_LIMITS, SubmissionError, expected_frames, validate

    protocol = protocol or load_protocol()
    out = check_out(out)
    if methods:
        bad = protocol.check_names(list(methods))
        if bad:
            raise InputError(bad[0])
    expected = expected_frames(data_root, split=split, kind=kind, splits=splits, protocol=protocol)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        def sink(scene, fid, arr):
            # <scene>/<frame_id>.npy: unambiguous even where frame ids repeat across scenes.
            d = stage / _PRED.get(expected.split_of[(scene, fid)], "predictions") / scene
            d.mkdir(parents=True, exist_ok=True)
            np.save(d / f"{fid}.npy", arr, allow_pickle=False)

        report = validate(submission, data_root, split=split, kind=kind, splits=splits,
                          limits=limits or DEFAULT_LIMITS, protocol=protocol, sink=sink,
                          expected=expected)  # fmt: skip
        if not report.ok:
            raise SubmissionError(report)
        summary = _score(stage, out, report, expected, data_root, protocol, methods=methods,
                         submission=submission, command=command, gdem_cache=gdem_cache)  # fmt: skip
        _publish(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return summary


def _score(stage, out, report, expected, data_root, protocol, *, methods, submission, command,
           gdem_cache) -> dict:  # fmt: skip
    from ..store import atomic_write_json
    from .evaluate import evaluate

    meta = report.meta = report.meta or {}
    kind = meta.get("prediction_kind")
    names = list(methods) if methods else list(meta.get("scaling", []))
    if "none" in names and kind != "metric-depth":
        raise InputError(f"scaling 'none' keeps the scale of metric-depth predictions, not {kind}")
    splits_used = set(expected.split_of.values())
    cal = _calibrate(stage, data_root, names, protocol, kind, splits_used)
    built = [(n, protocol.build(n, cal)) for n in names]
    cmd = command or ["uavid3d", "submit", "evaluate", str(submission), "--data", str(data_root),
                      "--out", str(out)] + (["--methods", *names] if methods else [])  # fmt: skip
    summary = evaluate(data_root, stage / "predictions", built, stage, pred_kind=kind,
                       command=cmd, gdem_cache=gdem_cache)  # fmt: skip
    rec = json.loads((stage / "protocol.json").read_text())
    rec["pred"] = str(out.resolve() / "predictions")
    rec["calibration"], rec["calibration_path"] = cal, None if cal is None else "calibration.json"
    rec["benchmark_protocol"] = {"version": protocol.version, "file": protocol.path,
                                 "splits": sorted(splits_used), "methods": names,
                                 "calibration": None if cal is None else {
                                     k: cal[k] for k in ("scale", "shift", "n_frames", "spread")}}  # fmt: skip
    atomic_write_json(stage / "protocol.json", rec)
    if cal is not None:
        atomic_write_json(stage / "calibration.json", {**cal, "pred": str(out.resolve() / _PRED["val"])})
    atomic_write_json(stage / "submission.json", report.to_json())
    atomic_write_json(stage / MARKER, _MARK)
    return summary
