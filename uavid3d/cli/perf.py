"""Command: ``perf`` (the benchmarks of :mod:`uavid3d.perf`; ``--build``: the build cost curve
of :mod:`uavid3d.perf.build_curve`)."""

from __future__ import annotations

import json
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser(
        "perf",
        help="time the hot paths against baselines measured in the same run; --build: the build cost curve",
        description="Time the hot paths (median of repeated runs, one core) next to a baseline "
        "measured in the same run, and print the ratio. With --build: synthesize one preset at "
        "several frame counts per scene and build it with each mapper, reporting per stage seconds "
        "per frame and peak memory, registration and camera-centre error against the synthetic "
        "truth (build_curve.json, build_curve.md, build_curve.png under --out; a benchmark, not a test).",
    )
    p.add_argument("names", nargs="*", help="benchmarks to run (default: all)")
    p.add_argument("--repeat", type=int, default=30, help="timed runs per figure (default 30)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--demo-evaluation", type=Path, metavar="DEMO_OUT",
                   help="time the evaluation phase of a finished `uavid3d demo --out DEMO_OUT` with the "
                   "demo's methods and with those it had when issue 17 was filed (same scenes, models, "
                   "worker pool), instead of the hot paths")  # fmt: skip
    b = p.add_argument_group("build cost curve (--build)")
    b.add_argument(
        "--build", action="store_true", help="run the build cost curve instead of the hot paths"
    )
    b.add_argument(
        "--out",
        type=Path,
        help="work folder of the curve (required with --build; a rerun reuses it)",
    )
    b.add_argument("--sizes", default="24,48,96,192,384", help="frames per scene, comma-separated "
                   "(default 24,48,96,192,384; split evenly over the scene's sequences)")  # fmt: skip
    b.add_argument("--mappers", default="global,incremental", help="SfM mappers, comma-separated, run in this "
                   "order, each at every size (default global,incremental)")  # fmt: skip
    b.add_argument("--preset", default="flat-urban", help="synthetic preset (default flat-urban)")
    b.add_argument("--scene", help="scene of the preset's recipe to build (default <preset>-a)")
    b.add_argument("--size", help="frame size HxW (default the demo's, 384x768)")
    b.add_argument("--seed", type=int, default=0, help="seed of the synthetic world (default 0)")
    b.add_argument(
        "--until", metavar="STAGE", help="build up to STAGE only (default: the whole build)"
    )
    b.add_argument("--fusion-upsample", type=int, help="the dense stage's fusion_upsample at every size "
                   "(default the recipe's, 2; 1 fuses ~4x fewer points: what fits 384 frames in memory)")
    b.add_argument("--memory-limit-gb", type=float, help="stop a stage whose processes hold more than this "
                   "(default: no limit)")  # fmt: skip
    b.add_argument("--memory-reserve-gb", type=float, default=1.5, help="stop a stage holding > 2 GB when "
                   "the machine gets below this much available memory (default 1.5)")  # fmt: skip
    p.set_defaults(func=_main)


def _ints(opt: str, text: str) -> list[int]:
    from ..errors import InputError

    try:
        return [int(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise InputError(f"{opt}: expected comma-separated integers, got {text!r}") from None


def _build(args) -> int:
    from ..errors import InputError
    from ..perf.build_curve import build_curve

    if args.out is None:
        raise InputError("--build needs --out DIR (the curve's work folder)")
    if args.names:
        raise InputError(f"--build runs the build cost curve, not benchmarks {args.names}")
    size = None
    if args.size:
        parts = args.size.lower().split("x")
        if len(parts) != 2 or not all(v.isdigit() for v in parts):
            raise InputError(f"--size: expected HxW, e.g. 384x768, got {args.size!r}")
        size = tuple(int(v) for v in parts)
    mappers = [m for m in args.mappers.replace(" ", "").split(",") if m]
    res = build_curve(args.out, preset=args.preset, sizes=_ints("--sizes", args.sizes), mappers=mappers,
                      size=size, seed=args.seed, scene=args.scene, until=args.until,
                      memory_limit_mb=None if args.memory_limit_gb is None else 1024 * args.memory_limit_gb,
                      reserve_mb=1024 * args.memory_reserve_gb, fusion_upsample=args.fusion_upsample)  # fmt: skip
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print((args.out / "build_curve.md").read_text(), end="")
    return 0


def _main(args) -> int:
    if args.build:
        return _build(args)
    if args.demo_evaluation is not None:
        from ..perf.evaluation import demo_evaluation_phase

        res = demo_evaluation_phase(args.demo_evaluation)
        print(json.dumps(res, indent=2) if args.json else "\n".join(f"{k:20s} {v}" for k, v in res.items()))
        return 0
    from ..perf import run

    res = run(args.names or None, repeat=args.repeat)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for name, figs in res.items():
            print(f"[{name}]")
            for k, v in figs.items():
                print(f"  {k:28s} {v}")
    return 0
