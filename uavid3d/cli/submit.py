"""Commands: ``submit validate|evaluate`` (:mod:`uavid3d.bench.submission`)."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("submit", help="validate or score a benchmark submission",
                       description="Validate an untrusted submission (folder, .zip or .h5) "
                       "and score it with the benchmark protocol (docs/protocol.md, "
                       "leaderboard/protocol.yaml): calibrated by the benchmark on the "
                       "submission's val frames, scored on its test frames. Every problem is named "
                       "in one report; a submission with any problem is not scored.")  # fmt: skip
    ss = p.add_subparsers(dest="submit_command", metavar="ACTION")
    for name, helptext in (("validate", "check a submission and print the report"),
                           ("evaluate", "validate, then score with uavid3d evaluate")):  # fmt: skip
        a = ss.add_parser(name, help=helptext)
        a.add_argument("submission", metavar="SUBMISSION", help="folder, .zip or .h5")
        a.add_argument("--data", required=True, help="ground-truth dataset root")
        a.add_argument("--split", default="auto", help="frames to cover: auto (default: the "
                       "protocol's val + test where the dataset has those lists, else all), all, "
                       "train, val, test")  # fmt: skip
        a.add_argument("--kind", default="all", choices=("dense", "sparse", "all"),
                       help="frame kinds to cover (default all, as uavid3d evaluate scores)")
        a.add_argument("--splits", help="folder of split frame lists")
        a.add_argument("--json", action="store_true", help="print the report as JSON")
        if name == "evaluate":
            a.add_argument("--out", required=True, help="results folder: absent, empty, or an "
                           "earlier submit evaluate result (replaced only when scoring completed)")
            a.add_argument("--methods", nargs="+", help="scaling methods, names from the "
                           "protocol (default: the submission's)")
            a.add_argument("--gdem-cache", help="where GDEM tiles are prepared from the ground "
                           "truth (default ~/.cache/uavid3d/gdem)")  # fmt: skip
        a.set_defaults(func=_main_validate if name == "validate" else _main_evaluate)
    p.set_defaults(func=lambda _args: _usage(p))


def _usage(parser) -> int:
    parser.print_help()
    return 2


def _print(report, as_json: bool) -> None:
    print(json.dumps(report.to_json(), indent=2) if as_json else report.text())


def _main_validate(args) -> int:
    from ..bench.submission import validate

    report = validate(args.submission, args.data, split=args.split, kind=args.kind, splits=args.splits)
    _print(report, args.json)
    return 0 if report.ok else 1


def _main_evaluate(args) -> int:
    from ..bench.submission import SubmissionError, evaluate_submission

    try:
        evaluate_submission(args.submission, args.data, args.out, methods=args.methods,
                            split=args.split, kind=args.kind, splits=args.splits,
                            gdem_cache=args.gdem_cache)  # fmt: skip
    except SubmissionError as e:
        _print(e.report, args.json)
        return 1
    print(f"scored; results in {args.out}")
    return 0
