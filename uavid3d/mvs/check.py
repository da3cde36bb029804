"""Figures of the dense stage on a synthetic preset with exact ground truth: dense depth vs GT
(AbsRel and coverage inside the scene's depth range), per-frame times and the LiDAR roof check,
for one or more back-ends. Used by ``scripts/mvs_cuda_check.sh`` and for the issue's numbers::

    python -m uavid3d.mvs.check --preset flat-urban --sequence seq1 --out /tmp/mvs-check \\
        --backends cpu-planesweep cuda-patchmatch

The workspace comes from the GT poses and K (``uavid3d.mvs.testing.workspace_from_scene``);
the builder gives the stage SfM poses aligned to the LiDAR instead.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

__all__ = ["run_check", "main"]


def run_check(synth_root: Path, out: Path, *, scene_id: str, sequence: str | None,
              backends: list[str], frames: slice = slice(None),
              overrides: dict | None = None) -> dict:  # fmt: skip
    from ..store import read_scene
    from .qa import depth_vs_gt, summarize_depth_vs_gt
    from .stage import CONFS, _merge, depth_relpath, main
    from .testing import workspace_from_scene

    sc = read_scene(synth_root / "gt" / scene_id)
    ids = [r.frame_id for r in sc.frames if sequence in (None, "all") or r.sequence == sequence]
    ws, names = workspace_from_scene(sc, out / "workspace", frames=ids)
    dense = list(names)[frames]
    lidar = [(sc.dir / f).resolve() for f in sc.meta.sources["lidar"]["files"]]
    results = {}
    for b in backends:
        t = time.perf_counter()
        main(_merge(CONFS[b], overrides or {}), ws, out / b, frames=dense, lidar=lidar,
             lidar_shift=sc.meta.global_shift, overwrite=True)  # fmt: skip
        wall = time.perf_counter() - t
        qa = json.loads((out / b / "qa.json").read_text())
        rows = [depth_vs_gt(np.load(out / b / depth_relpath(n)), sc.load_depth(names[n]),
                            sc.meta.depth_range) for n in dense]  # fmt: skip
        roof = qa["lidar_roof_check"] or {}
        results[b] = {
            "backend_ran": qa["backend"],
            "frames": len(dense),
            **(summarize_depth_vs_gt(rows) or {}),
            "mvs_s_per_frame": qa["times_s"]["mvs_per_frame"],
            "stage_s_per_frame": wall / len(dense),
            "stage_cpu_s": qa["times_s"]["total_cpu"],
            "times_s": qa["times_s"],
            "roof_point_to_surface": roof.get("point_to_surface"),
            "roof_point_to_cloud": roof.get("point_to_cloud"),
            "roof_n_used": roof.get("n_used"),
        }
    return {"scene": scene_id, "sequence": sequence, "depth_range": list(sc.meta.depth_range),
            "results": results}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m uavid3d.mvs.check", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--preset", default="flat-urban")
    ap.add_argument("--synth", type=Path, help="existing uavid3d.synth output (else generated)")
    ap.add_argument("--scene", help="GT scene id (default <preset>-a)")
    ap.add_argument("--sequence", default="seq1", help="sequence of the scene, or 'all'")
    ap.add_argument("--frames-per-sequence", type=int, default=30)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--backends", nargs="+", default=["auto"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", type=json.loads, default={}, metavar="JSON",
                    help='conf overrides merged into each preset, e.g. \'{"fusion_upsample": 1}\'')
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    synth = args.synth or args.out / "synth"
    if not (synth / "gt" / "dataset.json").exists():
        from ..synth import generate

        generate(args.preset, synth, seed=args.seed, frames=args.frames_per_sequence,
                 progress=False)  # fmt: skip
    res = run_check(synth, args.out, scene_id=args.scene or f"{args.preset}-a",
                    sequence=args.sequence, backends=args.backends, overrides=args.set)  # fmt: skip
    (args.out / "figures.json").write_text(json.dumps(res, indent=1))
    for b, r in res["results"].items():
        roof = r["roof_point_to_surface"] or {}
        print(f"{b} (ran: {r['backend_ran']}): AbsRel {r['abs_rel']:.4f}, coverage "
              f"{100 * r['coverage']:.1f} % (min frame {100 * r['coverage_min_frame']:.1f} %), "
              f"MVS {r['mvs_s_per_frame']:.2f} s/frame, stage {r['stage_s_per_frame']:.2f} s/frame; "
              f"roofs (n={r['roof_n_used']}): mean {roof.get('mean', float('nan')):.3f} m, "
              f"median {roof.get('median', float('nan')):.3f} m, "
              f"p80 {roof.get('p80', float('nan')):.3f} m")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
