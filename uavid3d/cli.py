"""Command line: ``uavid3d COMMAND ...``. Thin on purpose: each command lives in the module
that does the work, which exposes ``register(subparsers)``; that function adds the command's
parser and sets ``func`` to a callable taking the parsed arguments and returning an exit code.
Heavy imports happen inside the commands, so ``uavid3d --help`` stays fast.

Exit codes: 0 success, 1 the work failed (e.g. a check did not pass), 2 bad usage or bad input
(a clear message names the file and the problem), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__
from .errors import InputError, UavidError

# Modules that provide commands, in the order `--help` lists them.
COMMAND_MODULES = [
    "uavid3d.demo",
    "uavid3d.synth.cli",
    "uavid3d.build.cli",
    "uavid3d.gdem",
    "uavid3d.calibrate",
    "uavid3d.evaluate",
    "uavid3d.data.packed",
    "uavid3d.data.splits",
    "uavid3d.bench.submission",
    "uavid3d.bench.leaderboard",
    "uavid3d.perf",
]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


def versions() -> dict[str, str]:
    """Versions of uavid3d and its key dependencies (like ``rio --show-versions``)."""
    import platform
    from importlib import metadata

    out = {"uavid3d": __version__, "python": platform.python_version()}
    for dist in ("numpy", "pycolmap", "open3d-cpu", "open3d", "rasterio", "pyproj", "laspy",
                 "opencv-python-headless", "cloth-simulation-filter", "h5py", "pandas",
                 "dask", "distributed", "matplotlib", "torch"):  # fmt: skip
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    try:
        import rasterio

        out["gdal"] = rasterio.__gdal_version__
        import pyproj

        out["proj"] = pyproj.proj_version_str
    except ImportError:
        pass
    return out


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
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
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


if __name__ == "__main__":
    sys.exit(main())
