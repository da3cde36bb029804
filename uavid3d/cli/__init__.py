"""Command line: ``uavid3d COMMAND ...``. Thin on purpose: one module per command group in this
package (``uavid3d.cli.build``, ``uavid3d.cli.gdem``, ...), each exposing ``register(subparsers)``;
that function adds the group's parsers and sets ``func`` to a callable that turns the parsed
arguments into one library call and returns an exit code. Heavy imports happen inside the
commands, so ``uavid3d --help`` stays fast. Library code reports through :mod:`logging` (logger
``uavid3d``); this layer configures it (``-v`` / ``-q``).

Exit codes: 0 success, 1 the work failed (e.g. a check did not pass), 2 bad usage or bad input
(a clear message names the file and the problem), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from ..errors import InputError, UavidError
from ..logs import to_stderr
from ..versions import versions

# Modules that provide commands, in the order `--help` lists them.
COMMAND_MODULES = [f"uavid3d.cli.{m}" for m in (
    "demo", "synth", "build", "gdem", "evaluate", "predict", "data", "submit", "leaderboard", "perf", "check", "reproduce")]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class _Version(argparse.Action):
    def __init__(self, option_strings, dest, **kw):
        super().__init__(option_strings, dest, nargs=0, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        for k, v in versions().items():
            print(f"{k} {v}")
        parser.exit(0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uavid3d",
        description="Build the UAVid-3D-Scenes depth dataset, benchmark scale recovery "
        "(TanDepth and baselines) and load the data for training.",
        epilog="Conventions: docs/conventions.md. Exit codes: 0 ok, 1 failed, 2 bad input.",
    )
    p.add_argument("--version", action=_Version, help="print versions of uavid3d and its dependencies")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log lines (debug)")
    p.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return p


def log_level(verbose: int = 0, quiet: bool = False) -> int:
    """INFO by default, DEBUG with ``-v``, WARNING with ``-q``."""
    return logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    undo = to_stderr(log_level(args.verbose, args.quiet))
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except InputError as e:
        print(f"uavid3d {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except UavidError as e:  # the work failed (e.g. SfM found no model): one line, exit 1
        print(f"uavid3d {args.command}: failed: {e}", file=sys.stderr)
        return EXIT_FAILED
    except OSError as e:
        # A path the user gave that cannot be read or written (read-only, a folder, missing,
        # no permission) is bad input. An OSError without a file name is not about a user's
        # path: a bug or the machine, so its traceback stays.
        if e.filename is None:
            raise
        print(f"uavid3d {args.command}: error: {e.filename}: {e.strerror or e}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        undo()


if __name__ == "__main__":
    sys.exit(main())
