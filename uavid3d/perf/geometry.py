"""Camera geometry of built scenes against the synthetic truth, over presets, seeds and sizes:
``uavid3d check geometry`` (the README's geometry table).

Each case synthesizes a world (``uavid3d.synth.generate``), builds every scene of the preset's
recipe up to ``georeg`` (the published poses are the georeg stage's, byte for byte; ``full``
builds and publishes) and compares each registered camera centre with the truth. A scene the
geometry gate refuses counts as refused, with its failures, and its centres are still measured
(so the table shows what the gate kept out).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["camera_errors", "geometry_case", "markdown_table"]


def camera_errors(build_root: Path, gt_scene: Path) -> dict:
    """Camera-centre errors (m) of a scene's georeg model against its GT scene, per sequence
    and overall; registered / total frames."""
    import pycolmap

    from ..builder.frames import read_frames_json
    from ..camera import camera_center
    from ..store import read_scene

    rec = pycolmap.Reconstruction(str(build_root / "georeg" / "model"))
    shift = np.array(json.loads((build_root / "georeg" / "georeg.json").read_text())["global_shift"])
    info = read_frames_json(build_root / "frames")
    gt = read_scene(gt_scene)
    gt_by = {f.frame_id: f for f in gt.frames}
    of = {str(Path(f["image"]).relative_to("images")): f for f in info["frames"]}
    errs: dict[str, list[float]] = {}
    for i in rec.reg_image_ids():
        f = of[rec.images[i].name]
        c = rec.images[i].projection_center() + shift - np.asarray(gt.meta.global_shift)
        errs.setdefault(f["sequence"], []).append(float(np.linalg.norm(c - camera_center(gt_by[f["frame_id"]].cam_from_world))))
    allv = [e for v in errs.values() for e in v]
    return {"registered": len(allv), "frames": len(info["frames"]), "errors_m": allv,
            "median_m": float(np.median(allv)) if allv else None, "max_m": float(np.max(allv)) if allv else None,
            "sequences": {s: {"median_m": float(np.median(v)), "max_m": float(np.max(v)), "frames": len(v)}
                          for s, v in sorted(errs.items())}}  # fmt: skip


def geometry_case(out: Path, preset: str, seed: int, frames: int, size, *, full: bool = False,
                  rerun_from: str | None = None) -> dict:
    """One row of the table: synthesize, build each scene (``rerun_from``: rebuild from that
    stage on, e.g. to measure new georeferencing code on the same SfM), measure."""
    from ..builder.common import BuildError
    from ..builder.pipeline import QaRefused, run_build
    from ..builder.recipe import load_recipes
    from ..demo import recipes_dir
    from ..synth import generate

    raw = out / "raw"
    if not (raw / "world.json").exists():
        generate(preset, raw, seed=seed, frames=frames, size=size, progress=False)
    row = {"preset": preset, "seed": seed, "frames": frames, "size": list(size), "scenes": {}}
    for recipe in load_recipes(recipes_dir() / f"{preset}.yaml", inputs=raw):
        recipe.frames.size = [int(size[0]), int(size[1])]
        sc = {"published": True, "failures": []}
        try:
            run_build(recipe, out / "work", until=None if full else "georeg", rerun_from=rerun_from)
        except QaRefused as e:
            sc.update(published=False, failures=e.lines)
        except BuildError as e:
            sc.update(published=False, failures=[f"build failed: {e}"])
        root = out / "work" / "build" / recipe.scene
        if (root / "georeg" / "georeg.json").exists():
            sc.update(camera_errors(root, raw / "gt" / recipe.scene))
            fq = json.loads((root / "georeg" / "georeg.json").read_text()).get("frame_quality", {})
            sc["sigmas_m"] = [q["camera_sigma_m"] for q in fq.values() if q.get("camera_sigma_m") is not None]
            sc["sigma_m"] = float(np.median(sc["sigmas_m"])) if sc["sigmas_m"] else None
        row["scenes"][recipe.scene] = sc
    sig = [e for s in row["scenes"].values() for e in s.pop("sigmas_m", [])]
    row["sigma_m"] = float(np.median(sig)) if sig else None  # the GCP-limited camera sigma (georeg_qa)
    errs = [e for s in row["scenes"].values() for e in s.pop("errors_m", [])]
    row["published"] = all(s["published"] for s in row["scenes"].values())
    row["median_m"] = float(np.median(errs)) if errs else None  # over every frame of the build
    row["max_m"] = float(np.max(errs)) if errs else None
    return row


def markdown_table(rows: list[dict]) -> str:
    """The README table: one line per case and scene."""
    lines = ["| preset | seed | frames/seq | scene | published | registered | median (m) | max (m) | GCP sigma (m) | gate |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['preset']} | {r['seed']} | {r['frames']} | **all** | {'yes' if r['published'] else 'no'} | "
                     f"| {_m(r['median_m'])} | {_m(r['max_m'])} | {_m(r.get('sigma_m'))} | |")  # fmt: skip
        for name, s in r["scenes"].items():
            lines.append(f"| {r['preset']} | {r['seed']} | {r['frames']} | {name} | {'yes' if s['published'] else 'no'} "
                         f"| {s.get('registered', 0)}/{s.get('frames', '?')} | {_m(s.get('median_m'))} | {_m(s.get('max_m'))} "
                         f"| {_m(s.get('sigma_m'))} | {'; '.join(s['failures']) or 'passed'} |")  # fmt: skip
    ok = sum(r["published"] for r in rows)
    good = sum(r["published"] and r["median_m"] is not None and r["median_m"] <= 0.1 and r["max_m"] <= 0.3 for r in rows)
    lines.append("")
    lines.append(f"{ok} of {len(rows)} builds published every scene; {good} of {len(rows)} published with every camera "
                 "within 0.3 m of the truth and the median within 0.1 m.")
    pairs = [(s["median_m"], s["sigma_m"]) for r in rows for s in r["scenes"].values()
             if s.get("median_m") is not None and s.get("sigma_m")]  # fmt: skip
    if pairs:
        ratio = float(np.median([m / g for m, g in pairs]))
        lines.append(f"Median camera error / median GCP-limited sigma over {len(pairs)} scenes: {ratio:.2f} "
                     "(a 3D Gaussian's median is 0.89 sigma).")  # fmt: skip
    return "\n".join(lines) + "\n"


def _m(v) -> str:
    return "-" if v is None else f"{v:.3f}"
