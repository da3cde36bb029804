"""Command: ``predict`` (:mod:`uavid3d.bench.predict`): a dataset split through a depth model
into a benchmark submission."""

from __future__ import annotations

import json

from ..scaling.base import PRED_KINDS as KINDS


def register(sub) -> None:
    p = sub.add_parser("predict", help="run a depth model on a dataset split into a submission",
                       description="Run a Hugging Face depth-estimation model (a local folder or "
                       "a hub id in the local cache; nothing is downloaded) on the frames of a "
                       "split and write a submission that `uavid3d submit validate|evaluate` "
                       "takes. Resumable: frames already in --out are skipped. Needs "
                       "pip install 'uavid3d[models]'.")  # fmt: skip
    p.add_argument("--data", required=True, help="dataset root (dataset.json)")
    p.add_argument("--split", required=True, choices=("val", "test", "all"),
                   help="frames to predict; all = val + test (every frame without split lists)")
    p.add_argument("--model", required=True,
                   help="model folder or hub id in the local Hugging Face cache, e.g. "
                   "depth-anything/Depth-Anything-V2-Small-hf")  # fmt: skip
    p.add_argument("--out", required=True, help="submission folder to write (or resume)")
    p.add_argument("--batch-size", type=int, default=4, help="frames per forward pass (default 4)")
    p.add_argument("--device", default="auto", help="auto (CUDA if present), cpu, cuda or cuda:N")
    p.add_argument("--kind", choices=KINDS, help="prediction kind, for a model type whose kind "
                   "uavid3d does not know (default: from the model)")  # fmt: skip
    p.add_argument("--method", help="method name in submission.yaml (default: the model's name)")
    p.add_argument("--scaling", nargs="+", help="scaling methods to score it with (default: by "
                   "kind, e.g. tandepth camera-height reference-lsq)")  # fmt: skip
    p.add_argument("--splits", help="folder of split frame lists (default ROOT/splits)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_main)


def _main(args) -> int:
    from ..bench.predict import predict

    s = predict(args.data, args.split, args.model, args.out, batch_size=args.batch_size,
                device=args.device, kind=args.kind, method=args.method, scaling=args.scaling,
                splits=args.splits, progress=not args.no_progress)  # fmt: skip
    if args.json:
        print(json.dumps(s.to_json(), indent=2))
    else:
        print(f"{s.predicted} frames predicted, {s.skipped} already there, of {s.frames} "
              f"({s.frames_per_s} frames/s on {s.device}, {s.precision}); {s.kind} "
              f"submission in {s.out}")  # fmt: skip
    return 0
