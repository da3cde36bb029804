"""``uavid3d synth PRESET --out DIR [--seed N] [--frames N] [--size HxW] [--preview]
[--lens-distortion] [--video]``: write a synthetic world (layout: :mod:`uavid3d.synth`;
conventions: ``docs/conventions.md``). Parse, call :func:`uavid3d.synth.generate`, print a
summary. Also the home of :func:`parse_size` (``--size HxW``, used by ``uavid3d demo`` too)."""

from __future__ import annotations

import argparse

__all__ = ["register", "main", "parse_size"]


def parse_size(text: str) -> tuple[int, int]:
    """``"512x1024"`` -> (512, 1024) (H x W)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"size must look like 512x1024 (HxW), got {text!r}"
        ) from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError(f"size must be at least 16x16, got {text!r}")
    return h, w


def register(subparsers) -> None:
    from ..synth.presets import PRESETS

    p = subparsers.add_parser(
        "synth",
        help="generate a synthetic UAV world with exact ground truth",
        description="Render a UAVid-like synthetic world: video frames, LiDAR (LAS/LAZ), GDEM "
        "(GeoTIFF), GCPs, flight logs, exact GT depth (store layout) and simulated relative "
        "depth predictions.",
    )
    p.add_argument("preset", choices=sorted(PRESETS), help="world preset")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--frames", type=int, default=None, help="frames per sequence (default: preset)")
    p.add_argument(
        "--size",
        type=parse_size,
        default=None,
        metavar="HxW",
        help="frame size, e.g. 512x1024 (default: preset)",
    )
    p.add_argument("--preview", action="store_true", help="also write preview.png")
    p.add_argument(
        "--lens-distortion",
        action="store_true",
        help="raw frames through a wide-angle lens (OpenCV k1,k2,p1,p2); GT stays "
        "pinhole. With --size 540x1024 this gives the 4K (4096x2160) aspect",
    )
    p.add_argument("--video", action="store_true", help="also write sequences/<seq>/<seq>.mp4")
    p.add_argument("--srt", action="store_true",
                   help="also write flightlog/<seq>.SRT (the flight as DJI per-frame telemetry)")  # fmt: skip
    p.add_argument("--sequences", nargs="+", default=None, metavar="SEQ",
                   help="render only these sequences, e.g. seq3 (default: all); the world, LiDAR, "
                   "GDEM and GCP targets stay the whole preset's")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=main)


def main(args) -> int:
    from ..errors import InputError
    from ..synth.generate import generate

    if args.frames is not None and args.frames < 2:
        raise InputError(f"--frames must be >= 2, got {args.frames}")
    tm: dict = {}
    out = generate(args.preset, args.out, seed=args.seed, frames=args.frames, size=args.size,
                   preview=args.preview, distortion=True if args.lens_distortion else None,
                   video=args.video, progress=not args.no_progress, timings=tm,
                   srt=args.srt, sequences=args.sequences)  # fmt: skip
    parts = ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in tm.items() if k != "total_s")
    print(f"synth {args.preset} (seed {args.seed}) -> {out} in {tm['total_s']:.1f} s ({parts})")
    return 0
