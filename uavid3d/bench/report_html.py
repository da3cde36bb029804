"""The reproduction report (:mod:`.reproduce`; also the demo's): ``report.html``, one
self-contained page (HTML ``<table>`` elements, images inlined, no network resources), and
``report.md`` with the same tables in Markdown.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np

from .evaluate import TABLE_LABELS

__all__ = ["write", "qa_table", "table_html", "table_markdown", "img"]

_STYLE = ("body{font-family:sans-serif;max-width:1400px;margin:2em auto;font-size:14px}"
          "table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:2px 5px}"
          "td.paper{color:#666;background:#f6f6f6}tr.group th{background:#eef;text-align:left}"
          "td.num{text-align:right}td.label{white-space:nowrap}pre{background:#f6f6f6;padding:8px}caption{text-align:left;color:#444}")  # fmt: skip
PAPER_CSF = {"full_ms": 253, "fast_ms": 90, "sq_rel_increase": 0.004, "rmse_increase": 0.035}


def img(path: Path, width: int = 480) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode()
    return f'<img src="data:image/png;base64,{data}" width="{width}" alt="{html.escape(Path(path).name)}">'


def _num(v) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.3f}"


def _cells(row, metrics) -> list[tuple[str, str]]:
    """(text, css class) per cell: label, ours and paper per metric, own / frames."""
    e = row.ours or {}
    out = [(row.label + (f" ({row.note})" if row.note else ""), "label")]
    for k in metrics:
        out += [(_num(e.get(k)) if row.ours else "not run", "num"), (_num((row.paper or {}).get(k)), "num paper")]
    counts = f"{e['n_own']}/{e['n_frames']} ({e['n_fallback']} fb)" if row.ours else "-"
    anchors = f"{e['own_anchors']:.0f}" if row.ours and e.get("own_anchors") is not None else "-"
    return out + [(counts, "num"), (anchors, "num")]


def _head(metrics) -> list[str]:
    return ["Scaling"] + [h for k in metrics for h in (TABLE_LABELS[k], f"{TABLE_LABELS[k]} paper")] + ["own/frames", "anchors/frame (own)"]


def table_html(t) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in _head(t.metrics))
    body = []
    n = len(_head(t.metrics))
    for g in t.groups:
        body.append(f'<tr class="group"><th colspan="{n}">{html.escape(g.title)}</th></tr>')
        for r in g.rows:
            tds = "".join(f'<td class="{c}">{"<i>" + html.escape(s) + "</i>" if r.offline else html.escape(s)}</td>'
                          for s, c in _cells(r, t.metrics))  # fmt: skip
            body.append(f"<tr>{tds}</tr>")
    cap = f"Table {t.numeral}: {t.title}. Paper: {t.caption}"
    return (f'<table id="table-{t.numeral}"><caption>{html.escape(cap)}</caption><thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(body)}</tbody></table>")  # fmt: skip


def table_markdown(t) -> str:
    head = _head(t.metrics)
    lines = [f"### Table {t.numeral}: {t.title}", "", f"Paper: {t.caption}", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]  # fmt: skip
    for g in t.groups:
        lines.append(f"| **{g.title}** |" + " |" * (len(head) - 1))
        for r in g.rows:
            cells = [s for s, _ in _cells(r, t.metrics)]
            if r.offline:
                cells = [f"*{c}*" for c in cells]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _csf(out: Path, tables) -> tuple[str, str]:
    """The CSF timing (HTML, Markdown): median ms at full resolution and 64x128, and what the
    64x128 CSF costs in SqRel and RMSE (tandepth-fast - tandepth, Table I)."""
    p = out / "csf-timing" / "timing.json"
    if not p.exists():
        return "", ""
    t = json.loads(p.read_text())
    med = t.get("median_ms", {})
    deltas = []
    for g in tables[0].groups:
        rows = {r.method: r.ours for r in g.rows if r.ours}
        if "tandepth" in rows and "tandepth-fast" in rows:
            a, b = rows["tandepth"], rows["tandepth-fast"]
            deltas.append((g.title.split(" (")[0], b["sq_rel"] - a["sq_rel"], b["rmse"] - a["rmse"]))
    size = "x".join(str(v) for v in t.get("size") or [])
    lines = [f"Adapted CSF on {len(t['frames'])} frames of {t['model']} ({size} px, {t.get('cpu')} CPU cores): "
             f"full resolution {med.get('full', float('nan')):.0f} ms, 64x128 {med.get('64x128', float('nan')):.0f} ms, "
             f"64x128 with the bounded cloth of protocol 1.2 {med.get('64x128-bounded', float('nan')):.0f} ms "
             f"(median per frame, the CSF call alone, timed one after the other on the same frames). Paper (Intel i7-6700K, UFO Depth Oveselu): {PAPER_CSF['full_ms']} ms -> "
             f"{PAPER_CSF['fast_ms']} ms, SqRel +{PAPER_CSF['sq_rel_increase']}, RMSE +{PAPER_CSF['rmse_increase']}."]  # fmt: skip
    rows = [["model, scene", "SqRel increase (tandepth-fast - tandepth)", "RMSE increase"]]
    rows += [[d[0], f"{d[1]:+.4f}", f"{d[2]:+.3f}"] for d in deltas]
    th = "".join(f"<th>{html.escape(h)}</th>" for h in rows[0])
    trs = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows[1:])
    md = "\n".join(["| " + " | ".join(r) + " |" for r in rows[:1]] + ["|" + "---|" * len(rows[0])]
                   + ["| " + " | ".join(r) + " |" for r in rows[1:]])  # fmt: skip
    return (f"<p>{html.escape(lines[0])}</p><table id='csf-timing'><thead><tr>{th}</tr></thead><tbody>{trs}</tbody></table>",
            f"{lines[0]}\n\n{md}\n")  # fmt: skip


def qa_table(scene_dirs) -> str:
    """One row per built scene from its ``qa/report.json``: registration, georeferencing
    residual and warnings, dense labels and the LiDAR roof check ("" when none has one)."""
    head = ["scene", "registered", "SfM->LiDAR median (m)", "dense back-end", "dense frames",
            "labelled (mean)", "roofs median / mean / p80 (m)", "warnings"]  # fmt: skip
    rows = []
    for s in scene_dirs:
        rep = Path(s) / "qa" / "report.json"
        if not rep.exists():
            continue
        q = json.loads(rep.read_text())
        f, geo, d = q["frames"], q.get("georef") or {}, q.get("dense") or {}
        res = ((geo.get("residuals") or {}).get("sfm_to_lidar_stable") or {}).get("median_m")
        roof = (d.get("lidar_roof_check") or {}).get("point_to_surface") or {}

        def num(v, fmt="{:.3f}"):
            return "-" if v is None else fmt.format(v)

        rows.append([Path(s).name, f"{f['registered']}/{f['total']}", num(res), d.get("backend") or "none",
                     str(d.get("frames", 0)), num(d.get("mean_labelled"), "{:.1%}"),
                     " / ".join(num(roof.get(k)) for k in ("median", "mean", "p80")),
                     "; ".join(geo.get("warnings") or []) or "-"])  # fmt: skip
    if not rows:
        return ""
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    trs = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table id='qa'><thead><tr>{th}</tr></thead><tbody>{trs}</tbody></table>"


def _experiments(out: Path) -> list[list[str]]:
    rows = []
    for rec in sorted(out.glob("*/record.json")):
        r = json.loads(rec.read_text())
        rows.append([r.get("experiment", rec.parent.name), str(r.get("seconds")), r.get("date", ""), r.get("key", "")])
    return rows


def _intro(inp, wall_s: float) -> str:
    from .. import PROTOCOL_VERSION

    models = ", ".join(f"{m} ({p.kind})" for m, p in inp.preds.items())
    return (f"Dataset {inp.data} ({len(inp.digest['manifests'])} scenes); models {models}; calibration "
            f"(fixed and the CSF's rough scaling) on {inp.calibration_scene}; "
            f"{'all frames' if not inp.max_frames else f'at most {inp.max_frames} frames per scene'}; "
            f"protocol {PROTOCOL_VERSION} (docs/protocol.md). The paper's values (columns 'paper', grey) "
            f"are reported in the paper on its real data, not reproduced here; each group names the "
            f"paper scene beside it; '(variant)': a method of ours, not in the paper. 'own/frames': frames a method scaled itself (fb: by its fallback). "
            f"This run: {wall_s} s (experiments done before are reused; their times are listed below).")  # fmt: skip


def write(out: Path, tables, inp, *, title=None, sections=(), wall_s: float = 0.0) -> Path:
    """``out/report.html`` and ``out/report.md``; returns the HTML's path."""
    from ..store import atomic_write_bytes
    from .evaluate import open_scenes

    title = title or "uavid3d reproduce: the paper's experiments"
    csf_html, csf_md = _csf(out, tables)
    figs = [("Fig. 3: dataset analysis", out / "fig-3" / "fig3.png"), ("Fig. 6: error maps", out / "fig-6" / "fig6.png")]
    parts = [f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
             f"<style>{_STYLE}</style></head><body><h1>{html.escape(title)}</h1><p>{html.escape(_intro(inp, wall_s))}</p>"]  # fmt: skip
    md = [f"# {title}", "", _intro(inp, wall_s), ""]
    for t in tables:
        parts.append(f"<h2>Table {t.numeral}: {html.escape(t.title)}</h2>{table_html(t)}")
        md.append(table_markdown(t))
    parts.append(f"<h2>CSF timing</h2>{csf_html}")
    md += ["## CSF timing", "", csf_md]
    for name, p in figs:
        if p.exists():
            parts.append(f"<h2>{name}</h2>{img(p, 1200)}")
            md += [f"## {name}", "", f"![{name}]({p.relative_to(out)})", ""]
    qa = qa_table([s.dir for s in open_scenes(inp.data)])
    if qa:
        parts.append(f"<h2>Built scenes: QA</h2>{qa}")
    for name, body in sections:
        parts.append(f"<h2>{html.escape(name)}</h2>{body}")
    exps = _experiments(out)
    parts.append("<h2>Experiments</h2><table id='experiments'><thead><tr><th>experiment</th><th>seconds</th>"
                 "<th>date</th><th>key</th></tr></thead><tbody>"
                 + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in exps)
                 + "</tbody></table></body></html>")  # fmt: skip
    md += ["## Experiments", ""] + [f"- {r[0]}: {r[1]} s ({r[2]})" for r in exps]
    atomic_write_bytes(out / "report.md", ("\n".join(md) + "\n").encode())
    path = out / "report.html"
    atomic_write_bytes(path, "\n".join(parts).encode())
    return path
