"""``uavid3d reproduce [--data DATASET --pred MODEL_DIR ...] --out DIR``: parse, then call
:func:`uavid3d.bench.reproduce.reproduce` (the paper's Tables I-V, Fig. 3, Fig. 6 and the CSF
timing into ``DIR/report.html`` and ``DIR/report.md``). Without ``--data`` the synthetic
presets are generated small first (:func:`uavid3d.demo.synthetic.synthetic_inputs`)."""

from __future__ import annotations

from ..errors import InputError
from .synth import parse_size

__all__ = ["register", "main"]


def register(sub) -> None:
    from ..demo import DEMO_PRESETS
    from ..demo.synthetic import REPRODUCE_FRAMES, REPRODUCE_SIZE

    p = sub.add_parser(
        "reproduce",
        help="run the paper's experiments (Tables I-V, Fig. 3, Fig. 6, CSF timing) into one report",
        description="Run the paper's experiments on a dataset in the uavid3d layout (default: the "
        "synthetic presets, generated small) and write DIR/report.html and DIR/report.md with the "
        "paper's published values beside ours. Each experiment is a folder of DIR, reused when "
        "its inputs are unchanged: an interrupted run continues.",
    )
    p.add_argument("--data", help="dataset root (dataset.json) or scene folder; default: the synthetic presets")
    p.add_argument("--pred", nargs="+", metavar="MODEL_DIR",
                   help="prediction folders, one per model (named by the folder); needs --data")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--calibration-scene", help="scene to calibrate fixed and the CSF on (default the first; "
                   "synthetic: flat-urban-a, as the paper's UAVid Germany)")
    p.add_argument("--max-frames", type=int, help="at most this many frames per scene")
    p.add_argument("--presets", nargs="+", default=None,
                   help=f"synthetic presets without --data (default {' '.join(DEMO_PRESETS)})")
    p.add_argument("--frames", type=int, default=REPRODUCE_FRAMES,
                   help=f"synthetic: frames per sequence (default {REPRODUCE_FRAMES})")
    p.add_argument("--size", type=parse_size, default=REPRODUCE_SIZE, metavar="HxW",
                   help=f"synthetic: frame size (default {REPRODUCE_SIZE[0]}x{REPRODUCE_SIZE[1]})")
    p.add_argument("--seed", type=int, default=0, help="synthetic: seed of the world")
    p.add_argument("--workers", type=int, default=None,
                   help="processes for generating the presets and for each evaluation (default: the cores)")
    p.set_defaults(func=main)


def main(args) -> int:
    from pathlib import Path

    from ..bench.reproduce import reproduce

    data, preds, cal = args.data, args.pred, args.calibration_scene
    if data is None:
        if preds:
            raise InputError("--pred needs --data (without --data the synthetic presets bring their own)")
        from ..demo import DEMO_PRESETS
        from ..demo.synthetic import synthetic_inputs

        presets = tuple(args.presets or DEMO_PRESETS)
        data, preds = synthetic_inputs(Path(args.out) / "inputs", presets, frames=args.frames,
                                       size=args.size, seed=args.seed, workers=args.workers)  # fmt: skip
        cal = cal or ("flat-urban-a" if "flat-urban" in presets else None)
    elif not preds:
        raise InputError("--data needs --pred MODEL_DIR ... (one prediction folder per model)")
    import os

    report = reproduce(data, preds, args.out, calibration_scene=cal, max_frames=args.max_frames,
                       workers=args.workers or os.cpu_count() or 1)  # fmt: skip
    print(report)
    print(report.with_suffix(".md"))
    return 0
