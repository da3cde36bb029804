"""Tables I-V of the reproduction (:mod:`.reproduce`) in the paper's layout, each row with the
paper's published value beside ours (:mod:`.paper`), assembled from the experiments' folders.

Rows that are ours alone (variants of a paper method, models the paper did not run) carry no
paper value and say so; a dataset scene is compared with the paper scene it stands for
(:func:`.paper.paper_scene_of`), and where the paper's table lacks that scene with the table's
own scene, named in the group's title.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

from .paper import paper_result, paper_scene_of, paper_table, table_scene

__all__ = ["Row", "Group", "Table", "build_tables", "TABLE_NUMERALS"]

TABLE_NUMERALS = ("I", "II", "III", "IV", "V")
DA = "Depth Anything"
# Table IV's paper models, by a word of our model's folder name; a metric-depth model is
# compared with UniDepth, the paper's metric model.
PAPER_MODELS = (("v2", "Depth Anything V2"), ("da", DA), ("depth-anything", DA), ("unidepth", "UniDepth"))
PAPER_METRIC = "UniDepth"
_T1_PAPER = {"reference-lsq": "Reference", "fixed": "Fixed", "camera-height": "Cam. Height",
             "tandepth": "TanDepth", "none": "ZoeDepth* (metric model, no scaling)"}  # fmt: skip


@dataclass
class Row:
    label: str  # as printed
    method: str  # the evaluated method spec
    ours: dict | None  # summary entry: metrics and counts; None: not evaluated
    paper: dict | None  # the paper's metrics; None: not in the paper
    note: str = ""
    offline: bool = False


@dataclass
class Group:
    title: str
    rows: list[Row] = field(default_factory=list)


@dataclass
class Table:
    number: int
    title: str
    caption: str
    metrics: list[str]
    groups: list[Group] = field(default_factory=list)

    @property
    def numeral(self) -> str:
        return TABLE_NUMERALS[self.number - 1]


class _Results:
    """summary.json of every (experiment, model), read once."""

    def __init__(self, out: Path):
        self.out, self.cache = out, {}

    def get(self, exp: str, model: str, scene: str, method: str) -> dict | None:
        """The summary entry, plus ``own_anchors``: the mean anchors of the frames the method
        scaled itself (``mean_anchors`` counts a fallback's too)."""
        k = (exp, model)
        if k not in self.cache:
            p = self.out / exp / model / "summary.json"
            self.cache[k] = (json.loads(p.read_text()) if p.exists() else {}, _own_anchors(p.parent))
        summary, anchors = self.cache[k]
        e = summary.get(scene, {}).get(method)
        return None if e is None else {**e, "own_anchors": anchors.get((scene, method))}


def _own_anchors(d: Path) -> dict:
    p = d / "per_frame.csv"
    if not p.exists():
        return {}
    acc: dict = {}
    with open(p, newline="") as f:
        for r in csv.DictReader(f):
            if r["ok"] == "True" and not r["fallback"]:
                acc.setdefault((r["scene"], r["method"]), []).append(float(r["n_anchors"]))
    return {k: sum(v) / len(v) for k, v in acc.items()}


def _scene_title(n: int, sid: str, scene_name: str | None, model: str | None = None) -> tuple[str, str]:
    name, exact = table_scene(n, scene_name)
    who = f"{model}, " if model else ""
    note = f"paper: {name}{', ' + DA if model else ''}" if exact else f"paper: {name} (the paper's Table {TABLE_NUMERALS[n - 1]} has no {scene_name or 'matching scene'})"
    return f"{who}{sid} ({note})", name


def _table1(res: _Results, scenes, preds) -> Table:
    from .reproduce import TABLE1_METHODS

    e = paper_table(1)
    t = Table(1, "Scaling methods (paper Table I)", e["caption"], list(e["metrics"]))
    for model, p in preds.items():
        methods = list(TABLE1_METHODS) + (["none"] if p.kind == "metric-depth" else [])
        for sid, pname in scenes:
            title, ps = _scene_title(1, sid, pname, model)
            g = Group(title)
            for m in methods:
                label = _T1_PAPER.get(m)
                pm = "ZoeDepth* (UAVid-trained)" if m == "none" else DA
                g.rows.append(Row(label or m, m, res.get("table-1", model, sid, m),
                                  paper_result(1, ps, label, pm) if label else None,
                                  "" if label else "variant",
                                  offline=m.startswith("reference")))  # fmt: skip
            t.groups.append(g)
    return t


def _per_scene(n: int, title: str, res: _Results, scenes, model: str, specs) -> Table:
    """A table of the first model: per scene, rows (experiment, method, paper label, label)."""
    e = paper_table(n)
    t = Table(n, title, e["caption"], list(e["metrics"]))
    for sid, pname in scenes:
        gt, ps = _scene_title(n, sid, pname, model)
        g = Group(gt)
        for exp, method, plabel, label in specs:
            g.rows.append(Row(label, method, res.get(exp, model, sid, method), paper_result(n, ps, plabel)))
        t.groups.append(g)
    return t


def _table4(res: _Results, scenes, preds) -> Table:
    e = paper_table(4)
    t = Table(4, "Model comparison (paper Table IV)", e["caption"], list(e["metrics"]))
    paper_model = {m: PAPER_METRIC if p.kind == "metric-depth" else
                   next((pm for w, pm in PAPER_MODELS if w in m.lower().replace("_", "-").split("-")), None)
                   for m, p in preds.items()}  # fmt: skip
    for sid, pname in scenes:
        gt, ps = _scene_title(4, sid, pname)
        g = Group(gt)
        for model, p in preds.items():
            pm = paper_model.get(model)
            rows = [("reference-lsq", "Reference"), ("tandepth", "TanDepth")]
            rows += [("none", "None*")] if p.kind == "metric-depth" else []
            for method, plabel in rows:
                g.rows.append(Row(f"{model} ({pm or 'not in the paper'}): {plabel}", method,
                                  res.get("table-1", model, sid, method),
                                  paper_result(4, ps, plabel, pm) if pm else None,
                                  offline=method.startswith("reference")))  # fmt: skip
        t.groups.append(g)
    return t


def build_tables(out: Path, inp) -> list[Table]:
    """Tables I-V from the experiment folders under ``out`` for the inputs ``inp``
    (:class:`.reproduce.Inputs`)."""
    from .evaluate import open_scenes

    res = _Results(Path(out))
    scenes = [(s.scene_id, paper_scene_of(s)) for s in open_scenes(inp.data)]
    first = inp.first
    t2 = [("table-2-flow", "flow-triangulation", "Raw Triangulation OFlow (TOF)", "Raw triangulation (flow-triangulation)"),
          ("table-2-flow", "tandepth-flow:use_csf=false", "Scaled DA: TOF w/o CSF", "Scaled: TOF w/o CSF (tandepth-flow:use_csf=false)"),
          ("table-2-flow", "tandepth-flow", "Scaled DA: TOF w/ CSF", "Scaled: TOF w/ CSF (tandepth-flow)"),
          ("table-1", "tandepth", "Scaled DA: TanDepth", "Scaled: TanDepth (tandepth)")]  # fmt: skip
    t3 = [("table-3-ground", "tandepth:use_csf=false", "None", "None (tandepth:use_csf=false)"),
          ("table-1", "tandepth", "CSF", "CSF (tandepth)"),
          ("table-3-ground", "tandepth:semantic=true", "Sem.", "Semantic Road + Low veg. (tandepth:semantic=true)")]  # fmt: skip
    t5 = [(f"table-5-{d}" if d != 0.05 else "table-1", "tandepth", str(d).capitalize(),
           f"{str(d).capitalize()}{'' if d == 'original' else ' pts/m^2'}") for d in ("original", 0.005, 0.05, 0.5)]  # fmt: skip
    return [_table1(res, scenes, inp.preds),
            _per_scene(2, "Optical-flow triangulation (paper Table II)", res, scenes, first, t2),
            _per_scene(3, "Ground segmentation (paper Table III)", res, scenes, first, t3),
            _table4(res, scenes, inp.preds),
            _per_scene(5, "GDEM density (paper Table V)", res, scenes, first, t5)]  # fmt: skip
