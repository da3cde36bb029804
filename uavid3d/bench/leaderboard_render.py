"""Drawing the leaderboard: its entries (:mod:`uavid3d.bench.leaderboard`) as the Markdown
tables of ``leaderboard/README.md`` and the static ``leaderboard/index.html`` (sortable tables,
per-scene bar charts as inline SVG; no network resource of any kind, enforced by a
Content-Security-Policy). Rows of offline methods (the scaling registry's ``offline``, and the
paper's "reference") are in italics and never ranked.
"""

from __future__ import annotations

import html
import math

from ..metrics import LOWER_IS_BETTER, METRIC_KEYS
from .leaderboard import PAPER_NOTE, _slug

__all__ = ["METRIC_LABELS", "render_markdown", "render_html"]

METRIC_LABELS = {
    "abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE", "log_rmse": "LogRMSE",
    "delta1": "δ1", "delta2": "δ2", "delta3": "δ3",
    "fine_delta1": "δ̄1", "fine_delta2": "δ̄2", "fine_delta3": "δ̄3",
}  # fmt: skip
# The paper's tables name their ground-truth scaling "reference" (not a registered method).
PAPER_REFERENCE = "reference"


def _offline(scaling: str) -> bool:
    """Whether a row's scaling uses the ground truth: shown in italics and never "best"."""
    from ..scaling import is_offline

    return scaling == PAPER_REFERENCE or is_offline(scaling)


# -- tables --------------------------------------------------------------------------------------
def _boards(entries):
    """[(board id, title, entries)]: computed boards first (newest protocol first), then the
    paper's tables in order."""
    boards: dict[str, list[dict]] = {}
    for e in entries:
        boards.setdefault(e.get("board") or e["id"], []).append(e)

    def key(item):
        b, es = item
        paper = all(x["source"] == "paper" for x in es)
        return (paper, b if paper else "", str(es[0].get("title")))

    out = []
    for b, es in sorted(boards.items(), key=key):
        title = es[0]["title"] if es[0]["source"] == "paper" else b
        out.append((b, title, es))
    return out


def _rows(entries) -> list[dict]:
    rows = []
    paper = all(e["source"] == "paper" for e in entries)
    for e in entries:
        for r in e["results"]:
            rows.append({**r, "model": r.get("model", e["model"]), "entry": e["id"],
                         "offline": _offline(r["scaling"])})  # fmt: skip
    if not paper:  # paper tables keep the paper's order; results sort like a leaderboard
        scene_order = {s: i for i, s in enumerate(dict.fromkeys(r["scene"] for r in rows))}
        rows.sort(key=lambda r: (scene_order[r["scene"]], r["offline"], r["metrics"].get("abs_rel", math.inf)))
    return rows


def _columns(rows) -> list[str]:
    have = {k for r in rows for k in r["metrics"]}
    return [k for k in METRIC_KEYS if k in have]


def _best(rows, cols) -> set[tuple[int, str]]:
    """(row index, metric) of the best online value per scene (ties all win)."""
    best = set()
    for scene in {r["scene"] for r in rows}:
        idx = [i for i, r in enumerate(rows) if r["scene"] == scene and not r["offline"]]
        for k in cols:
            vals = [(round(rows[i]["metrics"][k], 3), i) for i in idx if k in rows[i]["metrics"]]
            if len(vals) < 2:
                continue
            target = min(v for v, _ in vals) if k in LOWER_IS_BETTER else max(v for v, _ in vals)
            best |= {(i, k) for v, i in vals if v == target}
    return best


def _fmt(v) -> str:
    return f"{v:.3f}"


def _has_variant(rows) -> bool:
    return any(r.get("variant") for r in rows)


def _has_counts(rows) -> bool:
    return any("n_frames" in r for r in rows)


def own_frames(r) -> int | None:
    """Frames the method scaled itself: ``n_own``, or for entries made before it was recorded,
    frames - unscaled - fallback (the same count)."""
    if isinstance(r.get("n_own"), int):
        return r["n_own"]
    if all(isinstance(r.get(k), int) for k in ("n_frames", "n_failed", "n_fallback")):
        return r["n_frames"] - r["n_failed"] - r["n_fallback"]
    return None


def _count_cells(r) -> list[str]:
    """Frames, frames the method could not scale, fallbacks used (protocol: never hidden), the
    share of frames it scaled itself and its AbsRel over those."""
    fb = ", ".join(f"{k} ×{v}" for k, v in sorted((r.get("fallbacks") or {}).items()))
    own, n = own_frames(r), r.get("n_frames")
    share = f"{100 * own / n:.0f}%" if own is not None and n else ""
    own_abs = (r.get("own_metrics") or {}).get("abs_rel")
    return [str(r.get("n_frames", "")), str(r.get("n_failed", "")), fb, share,
            "" if own_abs is None else _fmt(own_abs)]  # fmt: skip


_COUNT_HEAD = ["Frames", "Unscaled", "Fallback", "Own", "Own AbsRel↓"]


def _md_escape(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def _provenance_groups(es) -> list[list[dict]]:
    """Entries that one run made (same command, protocol, version, date): one provenance line
    each group, in first-appearance order."""
    groups: dict[tuple, list[dict]] = {}
    for e in es:
        key = (e["command"], e["protocol_version"], e["uavid3d_version"], e["date"])
        groups.setdefault(key, []).append(e)
    return list(groups.values())


def render_markdown(entries) -> str:
    from .. import PROTOCOL_VERSION

    out = [
        "# uavid3d leaderboard",
        "",
        "Generated by `uavid3d leaderboard render` from `leaderboard/entries/*.json`; do not edit "
        "by hand (`uavid3d leaderboard add RESULTS`, then render). Open `index.html` for sortable "
        "tables and per-scene plots.",
        "",
        f"Protocol {PROTOCOL_VERSION} (docs/protocol.md, leaderboard/protocol.yaml): metrics per "
        "frame on valid GT pixels inside the scene's depth range, mean over the frames of a scene "
        "a method scaled, its fallbacks included (as deployed); Own: the share of frames it scaled "
        "itself, Own AbsRel: over those alone. ↓ lower is better, ↑ "
        "higher is better; δT = share of pixels with max(D/D*, D*/D) < 1.25^T, δ̄T the same with "
        "1.025^T. Best online value per scene in **bold**; *italic* rows use the ground truth "
        "(Reference scaling: an offline upper bound, never ranked).",
        "",
    ]
    for _b, title, es in _boards(entries):
        rows = _rows(es)
        cols = _columns(rows)
        best = _best(rows, cols)
        variant = _has_variant(rows)
        paper = es[0]["source"] == "paper"
        out += [f"## {_md_escape(title)}", ""]
        if paper:
            out += [f"> **{PAPER_NOTE.capitalize()}.** {es[0].get('reference', '')}", ""]
            if es[0].get("caption"):
                out += [_md_escape(es[0]["caption"]), ""]
            out += [f"Protocol: {_md_escape(es[0].get('protocol', es[0]['protocol_version']))}.", ""]
        else:
            for g in _provenance_groups(es):
                e = g[0]
                ids = ", ".join(f"`{x['id']}`" for x in g)
                models = ", ".join(dict.fromkeys(_md_escape(str(x["model"])) for x in g))
                out.append(f"- {ids}: model {models}, protocol "
                           f"{e['protocol_version']}, uavid3d {e['uavid3d_version']}, {e['date']}; "
                           f"`{_md_escape(e['command'])}`")  # fmt: skip
            out.append("")
        counts = _has_counts(rows)
        head = ["Scene", "Model", "Scaling"] + (["Variant"] if variant else [])
        head += [METRIC_LABELS[k] + ("↓" if k in LOWER_IS_BETTER else "↑") for k in cols]
        head += _COUNT_HEAD if counts else []
        out += ["| " + " | ".join(head) + " |",
                "|" + "---|" * (3 + variant) + "---:|" * len(cols) + ("---:|---:|---|---:|---:|" if counts else "")]  # fmt: skip
        for i, r in enumerate(rows):
            it = "*" if r["offline"] else ""
            cells = [r["scene"], r["model"], it + r["scaling"] + it]
            if variant:
                cells.append(r.get("variant", ""))
            for k in cols:
                v = r["metrics"].get(k)
                s = "–" if v is None else _fmt(v)
                if v is not None and (i, k) in best:
                    s = f"**{s}**"
                elif v is not None and r["offline"]:
                    s = f"*{s}*"
                cells.append(s)
            if counts:
                cells += _count_cells(r)
            out.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
        out.append("")
    return "\n".join(out)


# -- HTML ----------------------------------------------------------------------------------------
_CSS = """
body{font:14px/1.45 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px auto;max-width:1280px;color:#1b1f24;padding:0 16px}
h1{font-size:24px;margin:0 0 4px} h2{font-size:18px;margin:32px 0 6px;border-bottom:1px solid #d0d7de;padding-bottom:4px}
.note{background:#fff8c5;border:1px solid #d4a72c;padding:6px 10px;border-radius:6px;display:inline-block;margin:4px 0}
.meta{color:#57606a;font-size:12px;margin:2px 0}
table.lb{border-collapse:collapse;margin:8px 0 12px;font-variant-numeric:tabular-nums}
table.lb th,table.lb td{border:1px solid #d0d7de;padding:3px 8px;white-space:nowrap}
table.lb th{background:#f6f8fa;cursor:pointer;user-select:none}
table.lb th[aria-sort=ascending]::after{content:" ▲"} table.lb th[aria-sort=descending]::after{content:" ▼"}
table.lb td.num{text-align:right} td.best{font-weight:700;background:#dafbe1} tr.offline td{font-style:italic;color:#57606a}
.plots{display:flex;flex-wrap:wrap;gap:12px} .plots figure{margin:0} figcaption{font-size:12px;color:#57606a}
"""


_JS = """
(function(){
  function val(td){var v=td.getAttribute('data-v');if(v===null||v==='')return null;var n=parseFloat(v);return isNaN(n)?v:n;}
  function sortTable(table,col,dir){
    var tb=table.tBodies[0],rows=Array.prototype.slice.call(tb.rows);
    rows.forEach(function(r,i){r._i=i;});
    rows.sort(function(a,b){
      var x=val(a.cells[col]),y=val(b.cells[col]);
      if(x===null&&y===null)return a._i-b._i; if(x===null)return 1; if(y===null)return -1;
      var c=(typeof x==='number'&&typeof y==='number')?x-y:String(x).localeCompare(String(y));
      return (dir==='desc'?-c:c)||a._i-b._i;});
    rows.forEach(function(r){tb.appendChild(r);});
    Array.prototype.forEach.call(table.tHead.rows[0].cells,function(th,i){
      if(i===col)th.setAttribute('aria-sort',dir==='desc'?'descending':'ascending');else th.removeAttribute('aria-sort');});
    table.setAttribute('data-sorted',col+':'+dir);
  }
  Array.prototype.forEach.call(document.querySelectorAll('table.lb'),function(table){
    Array.prototype.forEach.call(table.tHead.rows[0].cells,function(th,i){
      th.addEventListener('click',function(){
        var cur=th.getAttribute('aria-sort');
        var dir=cur?(cur==='ascending'?'desc':'asc'):(th.getAttribute('data-better')==='higher'?'desc':'asc');
        sortTable(table,i,dir);});});});
  // #sort=<table id>:<column>:<asc|desc> sorts on load (links, and the headless test).
  var m=/sort=([A-Za-z0-9_-]+):(\\d+):(asc|desc)/.exec(location.hash);
  if(m){var t=document.getElementById(m[1]);if(t)sortTable(t,parseInt(m[2],10),m[3]);}
  document.body.setAttribute('data-ready','1');
})();
"""


def _svg_bars(rows, scene: str, metric: str) -> str:
    """A horizontal bar chart of one metric over the rows of one scene (inline SVG)."""
    rs = [r for r in rows if r["scene"] == scene and metric in r["metrics"]]
    if not rs:
        return ""
    vmax = max(r["metrics"][metric] for r in rs) or 1.0
    if metric.startswith(("delta", "fine_delta")):
        vmax = 1.0
    lab_w, bar_w, h = 300, 220, 18
    W, H = lab_w + bar_w + 60, 24 + h * len(rs) + 6
    lower = metric in LOWER_IS_BETTER
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" '
             f'role="img" aria-label="{html.escape(scene)} {METRIC_LABELS[metric]}">',
             f'<text x="4" y="14" font-size="12" font-weight="600">{html.escape(METRIC_LABELS[metric])} '
             f'({"lower" if lower else "higher"} is better)</text>']  # fmt: skip
    for j, r in enumerate(rs):
        y = 24 + j * h
        v = r["metrics"][metric]
        w = max(1.0, bar_w * v / vmax)
        colour = "#8c959f" if r["offline"] else ("#2da44e" if r["scaling"] == "tandepth" else "#0969da")
        label = f"{r['model']} · {r['scaling']}" + (f" · {r['variant']}" if r.get("variant") else "")
        if len(label) > 48:
            label = label[:47] + "…"
        parts.append(f'<text x="{lab_w - 6}" y="{y + 12}" font-size="11" text-anchor="end">{html.escape(label)}</text>')
        parts.append(f'<rect x="{lab_w}" y="{y + 2}" width="{w:.1f}" height="{h - 5}" fill="{colour}"/>')
        parts.append(f'<text x="{lab_w + w + 4:.1f}" y="{y + 12}" font-size="11">{_fmt(v)}</text>')
    parts.append("</svg>")
    return "".join(parts)


def render_html(entries) -> str:
    from .. import PROTOCOL_VERSION

    e_ = html.escape
    body = [
        "<h1>uavid3d leaderboard</h1>",
        f'<p class="meta">Protocol {e_(PROTOCOL_VERSION)} (docs/protocol.md): metrics per frame on '
        "valid GT pixels in the scene's depth range, mean over the frames a method scaled, "
        "fallbacks included; Own: share of frames it scaled itself, Own AbsRel over those. Click a "
        "column header to sort. Bold: best "
        "online value per scene; italic rows use the ground truth (Reference scaling, offline, "
        "never ranked).</p>",
    ]
    for n, (b, title, es) in enumerate(_boards(entries)):
        rows = _rows(es)
        cols = _columns(rows)
        best = _best(rows, cols)
        variant = _has_variant(rows)
        tid = f"t{n}-{_slug(b)}"
        paper = es[0]["source"] == "paper"
        body.append(f'<section data-board="{e_(b)}" data-source="{"paper" if paper else "uavid3d"}">')
        body.append(f"<h2>{e_(title)}</h2>")
        if paper:
            body.append(f'<p class="note"><strong>{e_(PAPER_NOTE.capitalize())}.</strong> {e_(es[0].get("reference", ""))}</p>')
            if es[0].get("caption"):
                body.append(f'<p class="meta">{e_(es[0]["caption"])}</p>')
            body.append(f'<p class="meta">Protocol: {e_(str(es[0].get("protocol", es[0]["protocol_version"])))}</p>')
        else:
            for g in _provenance_groups(es):
                e = g[0]
                ids = ", ".join(f"<code>{e_(x['id'])}</code>" for x in g)
                models = ", ".join(dict.fromkeys(e_(str(x["model"])) for x in g))
                body.append(f'<p class="meta">{ids}: model {models}, protocol '
                            f'{e_(str(e["protocol_version"]))}, uavid3d {e_(str(e["uavid3d_version"]))}, '
                            f'{e_(str(e["date"]))}; <code>{e_(str(e["command"]))}</code></p>')  # fmt: skip
        head = [("Scene", "text"), ("Model", "text"), ("Scaling", "text")] + ([("Variant", "text")] if variant else [])
        ths = "".join(f'<th data-key="{k.lower()}">{k}</th>' for k, _ in head)
        ths += "".join(f'<th data-key="{k}" data-better="{"lower" if k in LOWER_IS_BETTER else "higher"}">'
                       f'{METRIC_LABELS[k]}{"↓" if k in LOWER_IS_BETTER else "↑"}</th>' for k in cols)  # fmt: skip
        counts = _has_counts(rows)
        if counts:
            ths += "".join(f'<th data-key="{_slug(h.lower().rstrip("↓"))}">{h}</th>' for h in _COUNT_HEAD)
        body.append(f'<table class="lb" id="{e_(tid)}"><thead><tr>{ths}</tr></thead><tbody>')
        for i, r in enumerate(rows):
            tds = [r["scene"], r["model"], r["scaling"]] + ([r.get("variant", "")] if variant else [])
            cells = "".join(f'<td data-v="{e_(str(t))}">{e_(str(t))}</td>' for t in tds)
            for k in cols:
                v = r["metrics"].get(k)
                cls = "num best" if (i, k) in best else "num"
                cells += (f'<td class="{cls}" data-v="{"" if v is None else repr(float(v))}">'
                          f'{"–" if v is None else _fmt(v)}</td>')  # fmt: skip
            if counts:
                n, failed, fb, share, own_abs = _count_cells(r)
                cells += (f'<td class="num" data-v="{e_(n)}">{e_(n)}</td><td class="num" data-v="{e_(failed)}">'
                          f'{e_(failed)}</td><td data-v="{e_(fb)}">{e_(fb)}</td>'
                          f'<td class="num" data-v="{e_(share.rstrip("%"))}">{e_(share)}</td>'
                          f'<td class="num" data-v="{e_(own_abs)}">{e_(own_abs)}</td>')  # fmt: skip
            body.append(f'<tr class="{"offline" if r["offline"] else ""}" data-entry="{e_(r["entry"])}">{cells}</tr>')
        body.append("</tbody></table>")
        plots = []
        for scene in dict.fromkeys(r["scene"] for r in rows):
            for k in ("abs_rel", "fine_delta1"):
                svg = _svg_bars(rows, scene, k)
                if svg:
                    plots.append(f"<figure><figcaption>{e_(scene)}</figcaption>{svg}</figure>")
        if plots:
            body.append(f'<div class="plots">{"".join(plots)}</div>')
        body.append("</section>")
    csp = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'; "
           "base-uri 'none'; form-action 'none'")  # fmt: skip
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f'<meta http-equiv="Content-Security-Policy" content="{csp}">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        "<title>uavid3d leaderboard</title>"
        f"<style>{_CSS}</style></head><body>\n" + "\n".join(body) + f"\n<script>{_JS}</script>\n</body></html>\n"
    )
