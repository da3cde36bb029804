"""The leaderboard: JSON entries in ``leaderboard/entries/``, rendered to ``leaderboard/README.md``
(tables like the paper's) and a static ``leaderboard/index.html`` (sortable tables, per-scene
bar charts as inline SVG; no network resource of any kind, enforced by a Content-Security-Policy).

An entry (``schema: 1``) records where its numbers come from::

    id, title, board           identity; entries of one board share a table
    source                     "uavid3d" (computed here) or "paper" (transcribed)
    protocol_version, command, date, model, uavid3d_version
    results: [ {scene, model?, scaling, variant?, label?, metrics: {abs_rel, ...},
                n_frames?, n_scaled?, n_failed?, n_fallback?, fallbacks?, n_own?,
                own_metrics?}, ... ]

``metrics`` are over every frame a method scaled (with its fallbacks, as deployed); ``n_own``
counts the frames it scaled itself and ``own_metrics`` are over those alone (docs/protocol.md).

Entries with ``source: paper`` carry ``reported_in_paper: true`` and the note
``"reported in the paper, real data, not reproduced here"``, which every rendering repeats.

``uavid3d leaderboard add RESULTS`` turns a results file of ``uavid3d evaluate`` (or of
``uavid3d submit evaluate``, or an entry) into an entry; ``uavid3d leaderboard render`` writes
README.md and index.html (drawn by :mod:`uavid3d.bench.leaderboard_render`).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import re
from pathlib import Path

from ..errors import InputError
from ..metrics import METRIC_KEYS

__all__ = [
    "SCHEMA",
    "PAPER_NOTE",
    "check_entry",
    "load_entries",
    "entry_from_results",
    "add_entry",
    "render",
]

SCHEMA = 1
PAPER_NOTE = "reported in the paper, real data, not reproduced here"
_REQUIRED = ("id", "title", "source", "protocol_version", "command", "date", "model",
             "uavid3d_version", "results")  # fmt: skip
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,100}$")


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
        own = r.get("own_metrics", {})
        if not isinstance(own, dict):
            p.append(f"{name}: results[{i}]: own_metrics must be an object")
            own = {}
        for k, v in [*m.items(), *own.items()]:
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
    for k in ("n_frames", "n_scaled", "n_failed", "n_fallback", "n_own"):
        v = r.get(k, (r.get("metrics") or {}).get(k) if isinstance(r.get("metrics"), dict) else None)
        if isinstance(v, int) and not isinstance(v, bool):
            out[k] = v
    fb = r.get("fallbacks")
    if isinstance(fb, dict) and all(isinstance(k, str) and isinstance(v, int) for k, v in fb.items()):
        out["fallbacks"] = dict(fb)
    out["metrics"] = _metrics_of(r)
    if isinstance(r.get("own"), dict) and _metrics_of(r["own"]):
        out["own_metrics"] = _metrics_of(r["own"])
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


def render(lb_dir="leaderboard") -> tuple[Path, Path]:
    """Write ``lb_dir/README.md`` and ``lb_dir/index.html`` from the entries."""
    from ..store import atomic_write_bytes
    from .leaderboard_render import render_html, render_markdown

    d = Path(lb_dir)
    entries = load_entries(d)
    if not entries:
        raise InputError(f"{d / 'entries'}: no entries to render")
    md, page = d / "README.md", d / "index.html"
    atomic_write_bytes(md, (render_markdown(entries) + "\n").encode())
    atomic_write_bytes(page, render_html(entries).encode())
    return md, page
