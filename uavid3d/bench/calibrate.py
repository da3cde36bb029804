"""``uavid3d calibrate``: the fixed (s, t) of the ``fixed`` method and of the adapted CSF's rough
scaling, calibrated on validation data (paper: "pre-compute a series of scaling factors on
frames from a validation dataset ... and use the median"; calibrated on UAVid Germany val).

Per frame: the prediction is resized to the GT size (bilinear, as the benchmark protocol) and
least squares in disparity space (paper Eq. 4) against 1/GT on valid GT pixels inside the
scene's depth range gives (s_i, t_i). The calibration is (median s_i, median t_i); the spread
and every per-frame pair are kept in the file.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["calibrate"]


def calibrate(data, pred, out, *, scenes=None, max_frames=None, pred_kind=None,
              command=None) -> dict:  # fmt: skip
    """Write ``out`` (calib.json) and return its contents."""
    from .. import PROTOCOL_VERSION
    from ..align import DegenerateFitError, lsq_scale_shift
    from ..metrics import valid_mask
    from ..scaling import to_disparity
    from ..scaling.base import CALIBRATION_FORMAT
    from ..store import atomic_write_json
    from .evaluate import Predictions, iter_frames

    preds = Predictions(pred, kind=pred_kind)
    per = []
    skipped = []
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
    if not per:
        raise InputError(f"no frame of {data} with a prediction in {pred} could be fitted")
    S = np.array([r["scale"] for r in per])
    T = np.array([r["shift"] for r in per])
    rec = {
        "format": CALIBRATION_FORMAT,
        "format_version": "1.0",
        "space": "disparity",
        "scale": float(np.median(S)),
        "shift": float(np.median(T)),
        "statistic": "median of per-frame least-squares (s, t) (paper Eq. 4)",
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
