"""Figures of the dense stage on a synthetic preset with exact ground truth: dense depth vs GT
(AbsRel and coverage inside the scene's depth range), per-frame times and the LiDAR roof check,
for one or more back-ends. Used by ``scripts/mvs_cuda_check.sh`` and for the issue's numbers::

    uavid3d check mvs --preset flat-urban --sequence seq1 --out /tmp/mvs-check \\
        --backends cpu-planesweep cuda-patchmatch

The workspace comes from the GT poses and K (``uavid3d.mvs.testing.workspace_from_scene``);
the builder gives the stage SfM poses aligned to the LiDAR instead.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

__all__ = ["run_check", "check_mvs", "summary_line"]


def run_check(synth_root: Path, out: Path, *, scene_id: str, sequence: str | None,
              backends: list[str], frames: slice = slice(None),
              overrides: dict | None = None) -> dict:  # fmt: skip
    from ..mvs.qa import depth_vs_gt, summarize_depth_vs_gt
    from ..mvs.stage import CONFS, _merge, depth_relpath
    from ..mvs.stage import main as run_stage
    from ..mvs.testing import workspace_from_scene
    from ..store import read_scene

    sc = read_scene(synth_root / "gt" / scene_id)
    ids = [r.frame_id for r in sc.frames if sequence in (None, "all") or r.sequence == sequence]
    ws, names = workspace_from_scene(sc, out / "workspace", frames=ids)
    dense = list(names)[frames]
    lidar = [(sc.dir / f).resolve() for f in sc.meta.sources["lidar"]["files"]]
    results = {}
    for b in backends:
        t = time.perf_counter()
        run_stage(_merge(CONFS[b], overrides or {}), ws, out / b, frames=dense, lidar=lidar,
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


def _ensure_synth(synth: Path, preset: str, seed: int, frames: int) -> Path:
    """The synthetic preset at ``synth``, generated unless it is there already."""
    if not (synth / "gt" / "dataset.json").exists():
        from ..synth import generate

        generate(preset, synth, seed=seed, frames=frames, progress=False)
    return synth


def summary_line(backend: str, r: dict) -> str:
    roof = r["roof_point_to_surface"] or {}
    return (f"{backend} (ran: {r['backend_ran']}): AbsRel {r['abs_rel']:.4f}, coverage "
            f"{100 * r['coverage']:.1f} % (min frame {100 * r['coverage_min_frame']:.1f} %), "
            f"MVS {r['mvs_s_per_frame']:.2f} s/frame, stage {r['stage_s_per_frame']:.2f} s/frame; "
            f"roofs (n={r['roof_n_used']}): mean {roof.get('mean', float('nan')):.3f} m, "
            f"median {roof.get('median', float('nan')):.3f} m, "
            f"p80 {roof.get('p80', float('nan')):.3f} m")  # fmt: skip


def check_mvs(out: Path, *, preset: str = "flat-urban", synth: Path | None = None,
              scene: str | None = None, sequence: str | None = "seq1", frames_per_sequence: int = 30,
              backends: tuple[str, ...] = ("auto",), seed: int = 0,
              overrides: dict | None = None) -> dict:  # fmt: skip
    """Synthesize ``preset`` (unless ``synth`` holds it), run the dense stage with each back-end
    on ``scene``'s ``sequence`` (``None`` or ``'all'``: every sequence) and write
    ``out/figures.json``; returns the figures (``run_check``'s)."""
    synth = _ensure_synth(synth or out / "synth", preset, seed, frames_per_sequence)
    res = run_check(synth, out, scene_id=scene or f"{preset}-a", sequence=sequence,
                    backends=list(backends), overrides=overrides)  # fmt: skip
    (out / "figures.json").write_text(json.dumps(res, indent=1))
    return res
