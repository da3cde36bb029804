"""``uavid3d demo [--quick] [--out DIR] ...``: parse, call :func:`uavid3d.demo.run_demo` (the
whole job on the synthetic world; it logs its progress on stdout)."""

from __future__ import annotations

from .synth import parse_size

__all__ = ["register", "main"]


def register(sub) -> None:
    from ..demo import DEMO_FRAMES, DEMO_PRESETS, DEMO_SCENES, DEMO_SIZE

    p = sub.add_parser(
        "demo",
        help="run the whole job on the synthetic world (synth, build, evaluate, leaderboard)",
        description="Synthesize the presets, build them through the real pipeline, evaluate all "
        "scaling methods on the simulated predictions of both model presets, render the "
        "leaderboard and an HTML report. Resumes where an interrupted run stopped.",
    )
    p.add_argument("--out", default="demo-out", help="output folder (default demo-out)")
    p.add_argument("--quick", action="store_true", help="the tiny preset only (minutes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic world")
    p.add_argument("--frames", type=int, default=None,
                   help=f"frames per sequence (default {DEMO_FRAMES}; --quick: the preset's)")
    p.add_argument("--size", type=parse_size, default=None, metavar="HxW",
                   help=f"frame size (default {DEMO_SIZE[0]}x{DEMO_SIZE[1]}; --quick: the preset's)")
    p.add_argument("--presets", nargs="+", default=None, help=f"presets (default {' '.join(DEMO_PRESETS)})")
    p.add_argument("--all-scenes", action="store_true",
                   help=f"build every scene of the presets' recipes (default: {' '.join(DEMO_SCENES)})")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes, one preset or scene each (default: the number of cores)")
    p.set_defaults(func=main)


def main(args) -> int:
    from ..demo import run_demo

    run_demo(args.out, quick=args.quick, seed=args.seed, frames=args.frames, size=args.size,
             presets=args.presets, workers=args.workers, all_scenes=args.all_scenes)  # fmt: skip
    return 0
