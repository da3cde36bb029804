"""Command: ``perf`` (the benchmarks of :mod:`uavid3d.perf`)."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser(
        "perf",
        help="time the hot paths against baselines measured in the same run",
        description="Time the hot paths (median of repeated runs, one core) next to a baseline "
        "measured in the same run, and print the ratio.",
    )
    p.add_argument("names", nargs="*", help="benchmarks to run (default: all)")
    p.add_argument("--repeat", type=int, default=30, help="timed runs per figure (default 30)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=_main)


def _main(args) -> int:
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
