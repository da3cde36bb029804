"""Commands: ``leaderboard add|render`` (:mod:`uavid3d.bench.leaderboard`)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("leaderboard", help="add results to the leaderboard and render it",
                       description="Leaderboard entries (leaderboard/entries/*.json) rendered to "
                       "leaderboard/README.md and a static, offline leaderboard/index.html.")  # fmt: skip
    ss = p.add_subparsers(dest="leaderboard_command", metavar="ACTION")
    a = ss.add_parser("add", help="add an evaluate results file (or folder) as an entry")
    a.add_argument("results", metavar="RESULTS", help="results JSON (or the --out folder of evaluate)")
    a.add_argument("--dir", default="leaderboard", help="leaderboard folder (default ./leaderboard)")
    a.add_argument("--id", help="entry id (default: from board, model, method and date)")
    a.add_argument("--title", help="entry title")
    a.add_argument("--board", help="board (table) to join, e.g. synthetic")
    a.add_argument("--model", help="model name, where the results do not say")
    a.add_argument("--command", help="the command that produced the results, where they do not say")
    a.add_argument("--date", help="date of the run (default: from the results, else today)")
    a.add_argument("--force", action="store_true", help="replace an entry with the same id")
    a.add_argument("--render", action="store_true", help="render README.md and index.html afterwards")
    a.set_defaults(func=_main_add)
    r = ss.add_parser("render", help="write README.md and index.html from the entries")
    r.add_argument("--dir", default="leaderboard", help="leaderboard folder (default ./leaderboard)")
    r.set_defaults(func=_main_render)
    p.set_defaults(func=lambda _args: _usage(p))


def _usage(parser) -> int:
    parser.print_help()
    return 2


def _main_add(args) -> int:
    from ..bench.leaderboard import add_entry, render

    prov = {k: getattr(args, k) for k in ("id", "title", "board", "model", "command", "date")}
    dst = add_entry(args.results, args.dir, force=args.force, **prov)
    print(dst)
    if args.render:
        for p in render(args.dir):
            print(p)
    return 0


def _main_render(args) -> int:
    from ..bench.leaderboard import render

    for p in render(args.dir):
        print(p)
    return 0
