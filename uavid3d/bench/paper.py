"""The paper's published values, for the reproduction report (:mod:`.reproduce`).

Tables I-IV are the leaderboard's transcriptions (``leaderboard/entries/paper-table-{1..4}.json``,
checked against the paper's LaTeX by ``tests/test_leaderboard.py``); Table V (GDEM density
ablation) is transcribed here, in the same entry schema, and kept out of the leaderboard's
entries (it has no method to rank). Every value is the paper's, on its real data.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

from ..errors import InputError
from .leaderboard import PAPER_NOTE

__all__ = ["PAPER_TABLE_V", "paper_table", "paper_scene_of", "paper_result", "table_scene", "PAPER_SCENES"]

ENTRIES = Path(__file__).resolve().parents[2] / "leaderboard" / "entries"
_REFERENCE = "H. Florea, S. Nedevschi, TanDepth: Leveraging Global DEMs for Metric Monocular Depth Estimation in UAVs"
_SIX = ["abs_rel", "sq_rel", "rmse", "fine_delta1", "fine_delta2", "fine_delta3"]


def _row(label: str, values) -> dict:
    return {"scene": "UFO Depth Oveselu", "model": "Depth Anything", "scaling": "tandepth",
            "label": label, "variant": f"GDEM density {label}", "metrics": dict(zip(_SIX, values, strict=True))}  # fmt: skip


# Table V of the paper ("Densification Ablation", UFO Depth Oveselu, Depth Anything + TanDepth).
PAPER_TABLE_V = {
    "schema": 1, "id": "paper-table-5", "source": "paper", "reported_in_paper": True, "note": PAPER_NOTE,
    "board": "paper-table-V", "title": "Paper, Table V: GDEM densification ablation",
    "caption": "TanDepth on UFO Depth Oveselu with the original TanDEM-X points and the GDEM "
    "densified to 0.005, 0.05 (the default of every other experiment) and 0.5 pts/m^2.",
    "reference": f"{_REFERENCE}, Table V", "protocol_version": "paper", "model": "Depth Anything",
    "metrics": _SIX, "latex_label": "tab:ablsamp",
    "results": [_row("Original", (0.051, 0.374, 5.676, 0.323, 0.581, 0.765)),
                _row("0.005", (0.049, 0.354, 5.561, 0.326, 0.586, 0.776)),
                _row("0.05", (0.048, 0.344, 5.498, 0.330, 0.592, 0.784)),
                _row("0.5", (0.049, 0.352, 5.559, 0.329, 0.593, 0.783))],
}  # fmt: skip

# The paper's four test scenes and the synthetic presets modelled on them (uavid3d.synth).
PAPER_SCENES = {"flat-urban": "UAVid Germany", "tiny": "UAVid Germany",
                "hilly-mixed": "UFO Depth Oveselu", "flat-shallow": "UFO Depth Chilia",
                "hilly-lake": "WildUAV"}  # fmt: skip
_KEYWORDS = {"germany": "UAVid Germany", "uavid": "UAVid Germany", "oveselu": "UFO Depth Oveselu",
             "chilia": "UFO Depth Chilia", "wild": "WildUAV"}  # fmt: skip


@cache
def _load(n: int) -> dict:
    if n == 5:
        return PAPER_TABLE_V
    p = ENTRIES / f"paper-table-{n}.json"
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"{p}: missing; the paper's tables ship with the repository") from None


def paper_table(n: int) -> dict:
    """The paper's Table ``n`` (1-5) as a leaderboard entry (``results``: scene, model, label,
    metrics)."""
    if n not in (1, 2, 3, 4, 5):
        raise ValueError(f"the paper has Tables I-V, not {n}")
    return _load(n)


def paper_scene_of(scene) -> str | None:
    """The paper scene a dataset scene stands for: ``scene.json`` ``extra.paper_scene``, else the
    synthetic preset it was generated from, else a keyword of its id; None when none fits."""
    extra = scene.meta.extra or {}
    if extra.get("paper_scene"):
        return str(extra["paper_scene"])
    if extra.get("preset") in PAPER_SCENES:
        return PAPER_SCENES[extra["preset"]]
    sid = scene.scene_id.lower()
    for preset, name in PAPER_SCENES.items():
        if sid.startswith(preset + "-"):
            return name
    return next((name for k, name in _KEYWORDS.items() if k in sid), None)


def table_scene(n: int, scene: str | None) -> tuple[str, bool]:
    """The paper scene of Table ``n`` to print beside a dataset scene standing for ``scene``:
    that scene when the table has it (True), else the table's first scene (False: the report
    names it, so the comparison is never silently across scenes)."""
    names = list(dict.fromkeys(_base(r["scene"]) for r in paper_table(n)["results"]))
    return (scene, True) if scene in names else (names[0], False)


def _base(name: str) -> str:
    return name.split(" (")[0]


def paper_result(n: int, scene: str, label: str, model: str | None = None) -> dict | None:
    """The metrics of the row ``label`` of Table ``n`` on ``scene`` (and ``model``), or None."""
    for r in paper_table(n)["results"]:
        if _base(r["scene"]) == scene and r["label"] == label and (model is None or r["model"] == model):
            return r["metrics"]
    return None
