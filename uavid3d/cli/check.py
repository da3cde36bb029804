"""Commands: ``check build`` and ``check mvs``, accuracy against exact ground truth (the
synthetic world's ``gt/``). They report figures; the build itself never reads ground truth."""

from __future__ import annotations

import json
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("check", help="compare built scenes or the dense stage with exact ground truth",
                       description="Accuracy figures against ground truth in the canonical layout "
                       "(the synthetic world's gt/ folder), printed as JSON or one line per back-end.")  # fmt: skip
    ss = p.add_subparsers(dest="action", metavar="ACTION")
    b = ss.add_parser("build", help="a built scene vs its ground truth: registration, camera centres, "
                      "scale, rotation, sparse and dense labels (JSON on stdout)")  # fmt: skip
    b.add_argument("built", type=Path, help="a built scene folder, e.g. work/dataset/flat-urban-a")
    b.add_argument("gt", type=Path, help="its ground truth, e.g. raw-flat-urban/gt/flat-urban-a")
    b.set_defaults(func=_build)
    m = ss.add_parser("mvs", help="the dense stage on a synthetic preset with GT poses, per back-end "
                      "(AbsRel, coverage, times, LiDAR roof check)")  # fmt: skip
    m.add_argument("--preset", default="flat-urban", help="synthetic preset (default flat-urban)")
    m.add_argument("--synth", type=Path, help="existing `uavid3d synth` output (else generated under --out)")
    m.add_argument("--scene", help="GT scene id (default <preset>-a)")
    m.add_argument("--sequence", default="seq1", help="sequence of the scene, or 'all' (default seq1)")
    m.add_argument("--frames-per-sequence", type=int, default=30, help="when generating (default 30)")
    m.add_argument("--out", type=Path, required=True, help="work folder; figures.json is written here")
    m.add_argument("--backends", nargs="+", default=["auto"], help="dense presets to run (default auto)")
    m.add_argument("--seed", type=int, default=0, help="seed of the synthetic world when generating")
    m.add_argument("--set", type=json.loads, default={}, metavar="JSON",
                   help='conf overrides merged into each preset, e.g. \'{"fusion_upsample": 1}\'')
    m.set_defaults(func=_mvs)
    g = ss.add_parser("geometry", help="camera centres of built scenes vs the synthetic truth over presets, seeds "
                      "and frame counts, and what the geometry gate published (a Markdown table)")  # fmt: skip
    g.add_argument("--out", type=Path, required=True, help="work folder (one sub-folder per case; table.md, rows.json)")
    g.add_argument("--presets", nargs="+", default=["flat-urban", "hilly-mixed"], help="synthetic presets")
    g.add_argument("--seeds", nargs="+", type=int, default=[101, 102, 103, 104, 105], help="world seeds")
    g.add_argument("--frames", nargs="+", type=int, default=[12, 24], help="frames per sequence")
    g.add_argument("--size", default="384x768", help="frame size HxW (default 384x768, the demo's)")
    g.add_argument("--full", action="store_true", help="build and publish (default: up to georeg, whose poses "
                   "are the published ones)")  # fmt: skip
    g.add_argument("--rerun-from", metavar="STAGE", help="rebuild from STAGE on in every case (e.g. georeg: new "
                   "georeferencing on the same SfM)")  # fmt: skip
    g.set_defaults(func=_geometry)
    p.set_defaults(func=lambda a: p.print_help() or 2)


def _build(args) -> int:
    from ..perf.compare import compare_to_gt

    print(json.dumps(compare_to_gt(args.built, args.gt), indent=2))
    return 0


def _mvs(args) -> int:
    from ..perf.mvs_check import check_mvs, summary_line

    res = check_mvs(args.out, preset=args.preset, synth=args.synth, scene=args.scene,
                    sequence=args.sequence, frames_per_sequence=args.frames_per_sequence,
                    backends=tuple(args.backends), seed=args.seed, overrides=args.set)  # fmt: skip
    for name, r in res["results"].items():
        print(summary_line(name, r))
    return 0


def _geometry(args) -> int:
    from ..perf.geometry import geometry_case, markdown_table
    from ..store import atomic_write_bytes, atomic_write_json

    size = tuple(int(v) for v in args.size.lower().split("x"))
    rows = []
    for preset in args.presets:
        for frames in args.frames:
            for seed in args.seeds:
                case = args.out / f"{preset}-s{seed}-f{frames}"
                rows.append(geometry_case(case, preset, seed, frames, size, full=args.full, rerun_from=args.rerun_from))
                r = rows[-1]
                print(f"{preset} seed {seed} frames {frames}: published {r['published']}, median "
                      f"{r['median_m']} m, max {r['max_m']} m", flush=True)  # fmt: skip
                atomic_write_json(args.out / "rows.json", rows)
    table = markdown_table(rows)
    atomic_write_bytes(args.out / "table.md", table.encode())
    print(table)
    return 0
