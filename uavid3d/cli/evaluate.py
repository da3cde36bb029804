"""Commands: ``calibrate`` and ``evaluate`` (:mod:`uavid3d.bench.calibrate`,
:mod:`uavid3d.bench.evaluate`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..scaling.base import PRED_KINDS

DATA_HELP = "GT dataset root (dataset.json) or one scene folder"
PRED_HELP = "prediction folder (<frame_id>.npy)"


def command_line(a: argparse.Namespace, name: str) -> list[str]:
    """The exact command that reproduces a run, rebuilt from the parsed arguments (so it is
    right however the CLI was entered: console script, ``python -m`` or ``cli.main(argv)``)."""
    cmd = ["uavid3d", name]
    for k, v in sorted(vars(a).items()):
        # --workers changes how long a run takes, not what it gives: not recorded.
        if k in ("func", "command", "workers") or v is None or v is False:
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
    _register_calibrate(sub)
    _register_evaluate(sub)


def _frames_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenes", nargs="+", help="only these scene ids")
    p.add_argument("--max-frames", type=int, help="at most this many frames per scene")


def _register_calibrate(sub) -> None:
    p = sub.add_parser("calibrate", help="fixed (s, t) from validation data (median of per-frame "
                       "least squares)",
                       description="Calibrate the fixed disparity-space scaling used by the "
                       "'fixed' method and the adapted CSF: median of per-frame least-squares "
                       "(s, t) against GT.")  # fmt: skip
    p.add_argument("--data", required=True, help=DATA_HELP)
    p.add_argument("--pred", required=True, help=PRED_HELP)
    p.add_argument("--out", required=True, help="calib.json to write")
    _frames_options(p)
    p.add_argument("--pred-kind", choices=PRED_KINDS)
    p.set_defaults(func=_calibrate)


def _register_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="score scale-recovery methods on a dataset",
                       description="Evaluate scale recovery (reference-lsq, fixed, camera-height, "
                       "tandepth, ...) on a dataset in the canonical layout with the benchmark "
                       "protocol; writes per_frame.csv, summary.json, protocol.json, table.md "
                       "and error maps.")  # fmt: skip
    p.add_argument("--data", required=True, help=DATA_HELP)
    p.add_argument("--pred", required=True, help=PRED_HELP)
    p.add_argument("--methods", nargs="+", required=True,
                   help="method names or specs name:key=value,... (e.g. tandepth:csf.size=full; "
                   "none: metric-depth predictions as they are)")  # fmt: skip
    p.add_argument("--out", required=True, help="results folder")
    p.add_argument("--calibration", help="calib.json from `uavid3d calibrate` (fixed, and the "
                   "CSF rough scaling of camera-height and tandepth)")  # fmt: skip
    _frames_options(p)
    p.add_argument("--error-maps", type=int, default=3, help="error-map PNGs per scene and method")
    p.add_argument("--gdem-cache", help="where GeoTIFFs are prepared on first use "
                   "(default ~/.cache/uavid3d/gdem)")  # fmt: skip
    p.add_argument("--pred-kind", choices=PRED_KINDS)
    p.add_argument("--agl", choices=("frames", "gdem"), default="frames",
                   help="AGL from frames.csv agl_m (default) or camera height minus the GDEM")  # fmt: skip
    p.add_argument("--workers", type=int, default=0,
                   help="processes scoring frames in parallel (default 0: one per core; the "
                   "results are those of one worker, timings aside)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="do not print the table")
    p.set_defaults(func=_evaluate)


def _calibrate(a) -> int:
    from ..bench.calibrate import calibrate

    rec = calibrate(a.data, a.pred, a.out, scenes=a.scenes, max_frames=a.max_frames,
                    pred_kind=a.pred_kind, command=command_line(a, "calibrate"))  # fmt: skip
    print(f"calibration s={rec['scale']:.6g} t={rec['shift']:.6g} from {rec['n_frames']} frames "
          f"-> {a.out}")  # fmt: skip
    return 0


def _evaluate(a) -> int:
    import os

    from ..bench.evaluate import evaluate, protocol

    summary = evaluate(a.data, a.pred, a.methods, a.out, calibration=a.calibration,
                       scenes=a.scenes, max_frames=a.max_frames, error_maps=a.error_maps,
                       gdem_cache=a.gdem_cache, pred_kind=a.pred_kind,
                       command=command_line(a, "evaluate"), agl_source=a.agl,
                       progress=not a.quiet,
                       workers=a.workers if a.workers > 0 else (os.cpu_count() or 1))  # fmt: skip
    if not a.quiet:
        print((Path(a.out) / "table.md").read_text(), end="")
        print(
            f"protocol {protocol()['version']}: resize bilinear -> scale -> "
            f"{protocol()['nonpositive_disparity']} -> clamp to range; results in {a.out}"
        )
    return 0 if summary else 1
