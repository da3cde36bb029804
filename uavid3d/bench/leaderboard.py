"""The leaderboard: JSON entries in ``leaderboard/entries/``, rendered to ``leaderboard/README.md``
(tables like the paper's) and a static ``leaderboard/index.html`` (sortable tables, per-scene
bar charts as inline SVG; no network resource of any kind, enforced by a Content-Security-Policy).

An entry (``schema: 1``) records where its numbers come from::

    id, title, board           identity; entries of one board share a table
    source                     "uavid3d" (computed here) or "paper" (transcribed)
    protocol_version, command, date, model, uavid3d_version
    results: [ {scene, model?, scaling, variant?, label?, metrics: {abs_rel, ...},
                n_frames?, n_unscaled?, fallback?}, ... ]

Entries with ``source: paper`` carry ``reported_in_paper: true`` and the note
``"reported in the paper, real data, not reproduced here"``, which every rendering repeats.

``uavid3d leaderboard add RESULTS`` turns a results file of ``uavid3d evaluate`` (or of
``uavid3d submit evaluate``, or an entry) into an entry; ``uavid3d leaderboard render`` writes
README.md and index.html.
"""

from __future__ import annotations

import datetime as _dt
import html
import json
import math
import re
from pathlib import Path

from ..errors import InputError
from ..metrics import LOWER_IS_BETTER, METRIC_KEYS

__all__ = [
    "SCHEMA",
    "PAPER_NOTE",
    "METRIC_LABELS",
    "check_entry",
    "load_entries",
    "entry_from_results",
    "add_entry",
    "render",
    "render_markdown",
    "render_html",
    "register",
]

SCHEMA = 1
PAPER_NOTE = "reported in the paper, real data, not reproduced here"
METRIC_LABELS = {
    "abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE", "log_rmse": "LogRMSE",
    "delta1": "δ1", "delta2": "δ2", "delta3": "δ3",
    "fine_delta1": "δ̄1", "fine_delta2": "δ̄2", "fine_delta3": "δ̄3",
}  # fmt: skip
_REQUIRED = ("id", "title", "source", "protocol_version", "command", "date", "model",
             "uavid3d_version", "results")  # fmt: skip
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,100}$")
# Methods that use the GT: shown in italics and never "best", as in the paper.
_OFFLINE = {"reference", "reference-lsq", "reference-median"}


# -- entries -------------------------------------------------------------------------------------
def check_entry(e) -> list[str]:
    """Problems of an entry (empty when it is well-formed)."""
    if not isinstance(e, dict):
        return ["an entry must be a JSON object"]
    name = e.get("id", "<no id>")
    p = [f"{name}: missing key {k!r}" for k in _REQUIRED if k not in e]
    if e.get("schema", SCHEMA) != SCHEMA:
        p.append(f"{name}: schema {e.get('schema')!r} is not {SCHEMA}")
    if "id" in e and not (isinstance(e["id"], str) and _ID.match(e["id"])):
        p.append(f"{name}: id must be letters, digits, '.', '_' or '-'")
    if e.get("source") not in ("uavid3d", "paper"):
        p.append(f"{name}: source must be 'uavid3d' or 'paper'")
    if e.get("source") == "paper" and not (e.get("reported_in_paper") is True and e.get("note") == PAPER_NOTE):
        p.append(f"{name}: paper entries need reported_in_paper: true and note {PAPER_NOTE!r}")
    res = e.get("results")
    if not isinstance(res, list) or not res:
        p.append(f"{name}: results must be a non-empty list")
        return p
    for i, r in enumerate(res):
        if not isinstance(r, dict):
            p.append(f"{name}: results[{i}] is not an object")
            continue
        for k in ("scene", "scaling"):
            if not isinstance(r.get(k), str) or not r.get(k):
                p.append(f"{name}: results[{i}] needs a string {k!r}")
        m = r.get("metrics")
        if not isinstance(m, dict):  # may be empty: a method that scaled no frame
            p.append(f"{name}: results[{i}] needs a metrics object")
            continue
        for k, v in m.items():
            if k not in METRIC_KEYS:
                p.append(f"{name}: results[{i}]: unknown metric {k!r}")
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                p.append(f"{name}: results[{i}]: metric {k} must be a finite number")
    return p


def load_entries(lb_dir) -> list[dict]:
    """Every entry of ``lb_dir/entries/*.json``; raises :class:`InputError` naming bad ones."""
    d = Path(lb_dir) / "entries"
    entries, problems = [], []
    for f in sorted(d.glob("*.json")):
        try:
            e = json.loads(f.read_text())
        except json.JSONDecodeError as ex:
            problems.append(f"{f}: not valid JSON ({ex})")
            continue
        pr = check_entry(e)
        if not pr and f.stem != e["id"]:
            pr = [f"{f}: file name must be <id>.json (id {e['id']!r})"]
        problems += [f"{f}: {x}" for x in pr]
        entries.append(e)
    if problems:
        raise InputError("bad leaderboard entries: " + "; ".join(problems))
    ids = [e["id"] for e in entries]
    if len(set(ids)) != len(ids):
        raise InputError(f"{d}: duplicate entry ids")
    return entries


def _metrics_of(d: dict) -> dict:
    src = d.get("metrics", d) if isinstance(d.get("metrics", d), dict) else d
    return {k: float(src[k]) for k in METRIC_KEYS if k in src and isinstance(src[k], (int, float))
            and not isinstance(src[k], bool)}  # fmt: skip


def _rows_from(obj) -> list[dict]:
    """Result rows from the shapes an evaluate run may write: a list of rows, or nested
    ``{scene: {method: metrics}}`` (optionally under ``scenes``/``results``)."""
    if isinstance(obj, dict):
        for key in ("results", "scenes", "per_scene"):
            if key in obj and isinstance(obj[key], (list, dict)):
                return _rows_from(obj[key])
        rows = []
        for scene, methods in obj.items():
            if not isinstance(methods, dict):
                continue
            for method, m in methods.items():
                if isinstance(m, dict) and (_metrics_of(m) or "n_frames" in m):
                    rows.append(_row(m, scene=scene, scaling=method))
        return rows
    if isinstance(obj, list):
        return [_row(r) for r in obj if isinstance(r, dict) and ("scene" in r or _metrics_of(r))]
    return []


def _row(r: dict, **given) -> dict:
    out = {"scene": str(given.get("scene") or r.get("scene", "")),
           "scaling": str(given.get("scaling") or r.get("scaling") or r.get("method", ""))}  # fmt: skip
    for k in ("model", "variant", "label", "fallback"):
        if isinstance(r.get(k), str):
            out[k] = r[k]
    for k in ("n_frames", "n_scaled", "n_failed", "n_fallback"):
        v = r.get(k, (r.get("metrics") or {}).get(k) if isinstance(r.get("metrics"), dict) else None)
        if isinstance(v, int) and not isinstance(v, bool):
            out[k] = v
    fb = r.get("fallbacks")
    if isinstance(fb, dict) and all(isinstance(k, str) and isinstance(v, int) for k, v in fb.items()):
        out["fallbacks"] = dict(fb)
    out["metrics"] = _metrics_of(r)
    return out


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", s).strip("-")[:80] or "entry"


def entry_from_results(obj: dict | list, *, id: str | None = None, title: str | None = None,
                       board: str | None = None, model: str | None = None,
                       command: str | None = None, date: str | None = None,
                       protocol_version: str | None = None) -> dict:  # fmt: skip
    """An entry from evaluate's results (or an entry, returned checked). Provenance missing from
    the results must come from the arguments; a missing field raises :class:`InputError`."""
    from .. import PROTOCOL_VERSION, __version__

    if isinstance(obj, dict) and isinstance(obj.get("results"), list) and "source" in obj:
        e = dict(obj)
    else:
        meta = obj if isinstance(obj, dict) else {}
        prov = meta.get("provenance", meta) if isinstance(meta.get("provenance", meta), dict) else meta
        prov = {**prov}
        e = {
            "schema": SCHEMA,
            "source": "uavid3d",
            "model": prov.get("model"),
            "method": prov.get("method"),
            "command": prov.get("command"),
            "date": prov.get("date"),
            "protocol_version": prov.get("protocol_version", PROTOCOL_VERSION),
            "uavid3d_version": prov.get("uavid3d_version", __version__),
            "dataset": prov.get("dataset"),
            "pred_kind": prov.get("pred_kind"),
            "results": _rows_from(obj.get("results", obj) if isinstance(obj, dict) else obj),
        }
    for k, v in (("model", model), ("command", command), ("date", date),
                 ("protocol_version", protocol_version), ("title", title), ("board", board)):  # fmt: skip
        if v is not None:
            e[k] = v
    e.setdefault("schema", SCHEMA)
    if not e.get("date"):
        e["date"] = _dt.date.today().isoformat()
    missing = [k for k in ("model", "command") if not e.get(k)]
    if missing:
        raise InputError(f"results lack {missing}; give them with " + " ".join(f"--{k}" for k in missing))
    e.setdefault("board", "results")
    e.setdefault("title", f"{e['model']}" + (f" ({e['method']})" if e.get("method") else ""))
    e["id"] = id or e.get("id") or _slug(f"{e['board']}-{e['model']}-{e.get('method') or ''}-{e['date']}")
    for r in e.get("results", []):
        r.setdefault("model", e["model"])
    problems = check_entry(e)
    if problems:
        raise InputError("not a valid leaderboard entry: " + "; ".join(problems))
    return e


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: results file missing") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from e


def _load_results(path: Path):
    """A results JSON, or an ``uavid3d evaluate --out`` folder: ``summary.json`` with the
    provenance of ``protocol.json`` (command, versions) and, from ``uavid3d submit evaluate``,
    ``submission.json`` (model, method)."""
    import shlex

    if not path.is_dir():
        return _read_json(path)
    if (path / "entry.json").is_file():
        return _read_json(path / "entry.json")
    if not (path / "summary.json").is_file():
        raise InputError(f"{path}: no summary.json (uavid3d evaluate output) or entry.json here")
    summary = _read_json(path / "summary.json")
    prov: dict = {}
    if (path / "protocol.json").is_file():
        rec = _read_json(path / "protocol.json")
        cmd = rec.get("command")
        prov["command"] = shlex.join(map(str, cmd)) if isinstance(cmd, list) else cmd
        prov["protocol_version"] = (rec.get("protocol") or {}).get("version")
        prov["uavid3d_version"] = (rec.get("versions") or {}).get("uavid3d")
        prov["pred_kind"] = rec.get("pred_kind")
        prov["dataset"] = Path(str(rec.get("data", ""))).name or None
    if (path / "submission.json").is_file():
        meta = _read_json(path / "submission.json").get("meta") or {}
        prov.update({k: meta[k] for k in ("model", "method") if isinstance(meta.get(k), str)})
    prov["date"] = _dt.date.fromtimestamp((path / "summary.json").stat().st_mtime).isoformat()
    return {"provenance": {k: v for k, v in prov.items() if v is not None}, "results": summary}


def add_entry(results, lb_dir="leaderboard", *, force: bool = False, **provenance) -> Path:
    """Add ``results`` (a JSON file or results folder) as ``lb_dir/entries/<id>.json``."""
    from ..store import atomic_write_bytes

    e = entry_from_results(_load_results(Path(results)), **provenance)
    dst = Path(lb_dir) / "entries" / f"{e['id']}.json"
    if dst.exists() and not force:
        raise InputError(f"{dst}: an entry with id {e['id']!r} exists; pass --id NEW or --force")
    atomic_write_bytes(dst, (json.dumps(e, indent=1, ensure_ascii=False) + "\n").encode())
    return dst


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
                         "offline": r["scaling"] in _OFFLINE})  # fmt: skip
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


def _count_cells(r) -> list[str]:
    """Frames, frames the method could not scale, and fallbacks used (protocol: never hidden)."""
    fb = ", ".join(f"{k} ×{v}" for k, v in sorted((r.get("fallbacks") or {}).items()))
    return [str(r.get("n_frames", "")), str(r.get("n_failed", "")), fb]


_COUNT_HEAD = ["Frames", "Unscaled", "Fallback"]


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
        f"Protocol {PROTOCOL_VERSION} (DESIGN.md section 5): metrics per frame on valid GT pixels "
        "inside the scene's depth range, mean over the frames of a scene. ↓ lower is better, ↑ "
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
                "|" + "---|" * (3 + variant) + "---:|" * len(cols) + ("---:|---:|---|" if counts else "")]  # fmt: skip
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
        f'<p class="meta">Protocol {e_(PROTOCOL_VERSION)}: metrics per frame on valid GT pixels in '
        "the scene's depth range, mean over frames. Click a column header to sort. Bold: best "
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
            ths += "".join(f'<th data-key="{h.lower()}">{h}</th>' for h in _COUNT_HEAD)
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
                n, failed, fb = _count_cells(r)
                cells += (f'<td class="num" data-v="{e_(n)}">{e_(n)}</td><td class="num" data-v="{e_(failed)}">'
                          f'{e_(failed)}</td><td data-v="{e_(fb)}">{e_(fb)}</td>')  # fmt: skip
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


def render(lb_dir="leaderboard") -> tuple[Path, Path]:
    """Write ``lb_dir/README.md`` and ``lb_dir/index.html`` from the entries."""
    from ..store import atomic_write_bytes

    d = Path(lb_dir)
    entries = load_entries(d)
    if not entries:
        raise InputError(f"{d / 'entries'}: no entries to render")
    md, page = d / "README.md", d / "index.html"
    atomic_write_bytes(md, (render_markdown(entries) + "\n").encode())
    atomic_write_bytes(page, render_html(entries).encode())
    return md, page


# -- CLI -----------------------------------------------------------------------------------------
def register(sub) -> None:
    p = sub.add_parser("leaderboard", help="add results to the leaderboard and render it",
                       description="Leaderboard entries (leaderboard/entries/*.json) rendered to "
                       "leaderboard/README.md and a static, offline leaderboard/index.html.")  # fmt: skip
    ss = p.add_subparsers(dest="leaderboard_command", metavar="ACTION")
    a = ss.add_parser("add", help="add an evaluate results file (or folder) as an entry")
    a.add_argument("results", metavar="RESULTS", help="results JSON (or the --out folder of evaluate)")
    a.add_argument("--dir", default="leaderboard", help="leaderboard folder (default ./leaderboard)")
    a.add_argument("--id", help="entry id (default: from board, model, method and date)")
    a.add_argument("--title", help="entry title")
    a.add_argument("--board", help="board (table) to join, e.g. synthetic")
    a.add_argument("--model", help="model name, where the results do not say")
    a.add_argument("--command", help="the command that produced the results, where they do not say")
    a.add_argument("--date", help="date of the run (default: from the results, else today)")
    a.add_argument("--force", action="store_true", help="replace an entry with the same id")
    a.add_argument("--render", action="store_true", help="render README.md and index.html afterwards")
    a.set_defaults(func=_main_add)
    r = ss.add_parser("render", help="write README.md and index.html from the entries")
    r.add_argument("--dir", default="leaderboard", help="leaderboard folder (default ./leaderboard)")
    r.set_defaults(func=_main_render)
    p.set_defaults(func=lambda _args: _usage(p))


def _usage(parser) -> int:
    parser.print_help()
    return 2


def _main_add(args) -> int:
    prov = {k: getattr(args, k) for k in ("id", "title", "board", "model", "command", "date")}
    dst = add_entry(args.results, args.dir, force=args.force, **prov)
    print(dst)
    if args.render:
        for p in render(args.dir):
            print(p)
    return 0


def _main_render(args) -> int:
    for p in render(args.dir):
        print(p)
    return 0
