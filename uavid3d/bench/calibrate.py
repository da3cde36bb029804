"""``uavid3d calibrate``: the fixed (s, t) of the ``fixed`` method and of the adapted CSF's rough
scaling, calibrated on validation data (paper: "pre-compute a series of scaling factors on
frames from a validation dataset ... and use the median"; calibrated on UAVid Germany val).

Per frame: the prediction is resized to the GT size (bilinear, as the benchmark protocol) and
least squares in disparity space (paper Eq. 4) against 1/GT on valid GT pixels inside the
scene's depth range gives (s_i, t_i). The calibration is one consistent pair: the (s_i, t_i) of
the frame with the median s_i (docs/protocol.md, "The calibration pair", has the measured
comparison); the pooled least squares and protocol 1.0's separate medians are recorded under
``candidates``, with the spread and every per-frame pair.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..scaling.base import CALIBRATION_FORMAT

__all__ = ["calibrate", "STATISTICS", "STATISTIC"]


STATISTICS = ("median-frame", "pooled-lsq", "median-separate")
STATISTIC = "median-frame"  # the protocol's pair (docs/protocol.md, "Calibration")


def calibrate(data, pred, out, *, scenes=None, max_frames=None, pred_kind=None,
              command=None, statistic: str = STATISTIC) -> dict:  # fmt: skip
    """Write ``out`` (calib.json) and return its contents. ``statistic`` (one of
    :data:`STATISTICS`) picks the pair; every candidate is recorded under ``candidates``."""
    from .. import PROTOCOL_VERSION
    from ..store import atomic_write_json
    from .evaluate import Predictions

    if statistic not in STATISTICS:
        raise InputError(f"calibration statistic must be one of {STATISTICS}, got {statistic!r}")
    preds = Predictions(pred, kind=pred_kind)
    per, skipped, sums = _per_frame_fits(data, preds, scenes, max_frames)
    if not per:
        raise InputError(f"no frame of {data} with a prediction in {pred} could be fitted")
    cands = _candidates(per, sums)
    S = np.array([r["scale"] for r in per])
    T = np.array([r["shift"] for r in per])
    rec = {
        "format": CALIBRATION_FORMAT,
        "format_version": "1.1",
        "space": "disparity",
        "scale": cands[statistic]["scale"],
        "shift": cands[statistic]["shift"],
        "statistic": statistic,
        "statistic_doc": _DOC[statistic],
        "candidates": cands,
        "n_frames": len(per),
        "spread": {
            "scale_iqr": [float(v) for v in np.percentile(S, [25, 75])],
            "shift_iqr": [float(v) for v in np.percentile(T, [25, 75])],
        },
        "pred_kind": preds.kind,
        "data": str(Path(data).resolve()),
        "pred": str(Path(pred).resolve()),
        "scenes": sorted({r["scene"] for r in per}),
        "protocol_version": PROTOCOL_VERSION,
        "command": command if command is not None else sys.argv,
        "skipped": skipped,
        "per_frame": per,
    }
    atomic_write_json(out, rec)
    return rec


_DOC = {
    "median-frame": "the per-frame least-squares (s, t) (paper Eq. 4) of the frame with the "
                    "median scale: one pair a validation frame had",
    "pooled-lsq": "least squares (paper Eq. 4) over the valid pixels of all frames pooled",
    "median-separate": "median of the per-frame scales and median of the per-frame shifts, "
                       "taken separately (protocol 1.0; a pair no frame had)",
}


def _per_frame_fits(data, preds, scenes, max_frames):
    """Per-frame least-squares pairs, skipped frames, and the pooled normal-equation sums
    (n, sum x, sum x^2, sum y, sum xy) over every fitted frame's valid pixels."""
    from ..align import DegenerateFitError, lsq_scale_shift
    from ..metrics import valid_mask
    from ..scaling import to_disparity
    from .evaluate import iter_frames

    per, skipped = [], []
    sums = np.zeros(5)
    for item in iter_frames(data, preds, scenes=scenes, max_frames=max_frames):
        lo, hi = item.scene.meta.depth_range
        m = valid_mask(item.gt, min_depth=lo, max_depth=hi)
        x = to_disparity(item.rel, preds.kind)
        y = np.where(m, 1.0 / np.where(m, item.gt, 1.0), np.nan)
        try:
            s, t = lsq_scale_shift(x, y, m)
        except DegenerateFitError as e:
            skipped.append({"scene": item.scene.scene_id, "frame_id": item.record.frame_id,
                            "reason": str(e)})  # fmt: skip
            continue
        per.append({"scene": item.scene.scene_id, "frame_id": item.record.frame_id,
                    "scale": s, "shift": t})  # fmt: skip
        ok = m & np.isfinite(x)
        xv, yv = x[ok].astype(np.float64), y[ok].astype(np.float64)
        sums += [xv.size, xv.sum(), xv @ xv, yv.sum(), xv @ yv]
    return per, skipped, sums


def _candidates(per: list, sums) -> dict:
    """Every candidate pair of :data:`STATISTICS` from the per-frame fits and pooled sums."""
    S = np.array([r["scale"] for r in per])
    T = np.array([r["shift"] for r in per])
    # The frame with the median scale (odd n: the median itself; even n: the lower one).
    i = int(np.argsort(S, kind="stable")[(len(S) - 1) // 2])
    n, sx, sxx, sy, sxy = (float(v) for v in sums)
    det = n * sxx - sx * sx
    if det > 0:
        ps = (n * sxy - sx * sy) / det
        pooled = {"scale": ps, "shift": (sy - ps * sx) / n}
    else:
        pooled = {"scale": float("nan"), "shift": float("nan")}
    return {
        "median-frame": {"scale": float(S[i]), "shift": float(T[i]),
                         "frame": f"{per[i]['scene']}/{per[i]['frame_id']}"},  # fmt: skip
        "pooled-lsq": pooled,
        "median-separate": {"scale": float(np.median(S)), "shift": float(np.median(T))},
    }
