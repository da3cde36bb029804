"""The demo's HTML report: the evaluation tables and error maps per model and scene, the QA of
the built scenes, timings and build stages, in one self-contained page."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

__all__ = ["write_report"]


def _img(path: Path, width: int = 480) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img src="data:image/png;base64,{data}" width="{width}" alt="{html.escape(path.name)}">'


def _qa_table(scene_dirs) -> str:
    """One row per built scene from its ``qa/report.json``: registration, georeferencing
    residual and warnings, dense labels and the LiDAR roof check."""
    head = ["scene", "registered", "SfM->LiDAR median (m)", "dense back-end", "dense frames",
            "labelled (mean)", "roofs median / mean / p80 (m)", "warnings"]  # fmt: skip
    rows = []
    for s in scene_dirs:
        rep = s / "qa" / "report.json"
        if not rep.exists():
            continue
        q = json.loads(rep.read_text())
        f, geo, d = q["frames"], q.get("georef") or {}, q.get("dense") or {}
        res = ((geo.get("residuals") or {}).get("sfm_to_lidar_stable") or {}).get("median_m")
        roof = (d.get("lidar_roof_check") or {}).get("point_to_surface") or {}

        def num(v, fmt="{:.3f}"):
            return "-" if v is None else fmt.format(v)

        rows.append([s.name, f"{f['registered']}/{f['total']}", num(res), d.get("backend") or "none",
                     str(d.get("frames", 0)), num(d.get("mean_labelled"), "{:.1%}"),
                     " / ".join(num(roof.get(k)) for k in ("median", "mean", "p80")),
                     "; ".join(geo.get("warnings") or []) or "-"])  # fmt: skip
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    trs = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{trs}</tbody></table>"


def write_report(out: Path, results, datasets, build_info, timings) -> Path:
    """A self-contained HTML page (images inlined, no network resources)."""
    from ..store import atomic_write_bytes

    parts = ["<!doctype html><meta charset='utf-8'><title>uavid3d demo report</title>",
             "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px}"
             "pre{background:#f6f6f6;padding:8px}</style>",
             "<h1>uavid3d demo report</h1>",
             "<p>Synthetic world (exact ground truth), built through the real pipeline, scored "
             "with protocol 1.0 (docs/protocol.md) against the built depth labels. In each table "
             "'own' is the share of frames a method scaled itself (no fallback); the second "
             "table gives the metrics over those frames alone.</p>"]  # fmt: skip
    for model, by_scene in results.items():
        parts.append(f"<h2>Model {html.escape(model)}</h2>")
        for scene, d in by_scene.items():
            parts.append(f"<h3>{html.escape(scene)}</h3>")
            table = d / "table.md"
            if table.exists():
                parts.append(f"<pre>{html.escape(table.read_text())}</pre>")
            maps = sorted((d / "error_maps").glob("*.png"))[:4]
            parts.append("".join(_img(m) for m in maps))
    parts.append("<h2>Built scenes: QA</h2>")
    scene_dirs = [s for dirs in datasets.values() for s in dirs]
    parts.append(_qa_table(scene_dirs))
    for s in scene_dirs:
        for png in sorted(s.glob("qa/*.png")):
            parts.append(f"<h3>{html.escape(s.name)}: {html.escape(png.stem)}</h3>{_img(png, 900)}")
    parts.append(f"<h2>Timings (s)</h2><pre>{html.escape(json.dumps(timings, indent=1))}</pre>")
    parts.append(f"<h2>Build stages</h2><pre>{html.escape(json.dumps(build_info, indent=1, default=str)[:20000])}</pre>")
    path = out / "report.html"
    atomic_write_bytes(path, "\n".join(parts).encode())
    return path
