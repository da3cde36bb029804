"""Leaderboard: paper numbers transcribed exactly (checked against the paper's LaTeX), entries
from real `uavid3d evaluate` output, README/HTML rendering, and the page opened in headless
Chromium (sorted by its own JavaScript, read back from the DOM)."""

from __future__ import annotations

import argparse
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from html_support import HtmlTables as _Tables
from html_support import chromium as _chromium
from html_support import needs_chromium

from uavid3d import PROTOCOL_VERSION
from uavid3d.bench.leaderboard import (
    PAPER_NOTE,
    add_entry,
    check_entry,
    entry_from_results,
    load_entries,
    render,
)
from uavid3d.bench.leaderboard_render import render_html, render_markdown
from uavid3d.cli.leaderboard import register
from uavid3d.errors import InputError

REPO = Path(__file__).resolve().parents[1]
LB = REPO / "leaderboard"
FULL = ["abs_rel", "sq_rel", "rmse", "log_rmse", "delta1", "delta2", "delta3",
        "fine_delta1", "fine_delta2", "fine_delta3"]  # fmt: skip


def _paper() -> Path | None:
    for base in (REPO.parent / "shared" / "paper", Path("/work/shared/paper")):
        hits = sorted(base.glob("*.txt")) if base.is_dir() else []
        if hits:
            return hits[0]
    return None


def _latex_rows(src: str, label: str) -> list[list[str]]:
    """Data rows (top-level cells) of the tabular of the table labelled ``label``."""
    i = src.index(f"\\label{{{label}}}")
    b = src.index("\\begin{tabular}", src.rindex("\\begin{table", 0, i)) + len("\\begin{tabular}")
    body = src[b : src.rindex("\\end{tabular}", 0, i)]
    body = body[body.index("\\hline") + len("\\hline") :]
    rows, cells, cur, depth, j = [], [], "", 0, 0
    while j < len(body):
        if body.startswith("\\begin{tabular}", j):
            depth += 1
        elif body.startswith("\\end{tabular}", j):
            depth -= 1
        if depth == 0 and body.startswith("\\\\", j):
            rows.append(cells + [cur])
            cells, cur, j = [], "", j + 2
            continue
        if depth == 0 and body[j] == "&":
            cells.append(cur)
            cur, j = "", j + 1
            continue
        cur += body[j]
        j += 1
    return [r for r in rows if len(r) > 1]


@pytest.fixture(scope="module")
def entries():
    return load_entries(LB)


def test_paper_entries_match_the_paper_latex(entries):
    paper = _paper()
    if paper is None:
        pytest.skip("the paper's LaTeX (shared/paper/*.txt) is not beside this checkout")
    src = paper.read_text()
    by_id = {e["id"]: e for e in entries}
    n = 0
    for eid in ("paper-table-1", "paper-table-2", "paper-table-3", "paper-table-4"):
        e = by_id[eid]
        keys = e["metrics"]
        rows = _latex_rows(src, e["latex_label"])
        assert len(rows) == len(e["results"]), eid
        for tex, res in zip(rows, e["results"], strict=True):
            nums = [float(re.search(r"\d+\.\d+", c).group(0)) for c in tex[-len(keys) :]]
            assert [res["metrics"][k] for k in keys] == nums, (eid, res["scene"], res.get("label"))
            n += 1
    assert n == 20 + 4 + 7 + 21


def test_paper_entries_are_marked_everywhere(entries):
    paper = [e for e in entries if e["source"] == "paper"]
    assert len(paper) == 4
    for e in paper:
        assert e["reported_in_paper"] is True and e["note"] == PAPER_NOTE
        assert e["protocol_version"] == "paper" and e["uavid3d_version"] is None
    md = render_markdown(entries)
    assert md.count(f"**{PAPER_NOTE.capitalize()}.**") == 4
    page = render_html(entries)
    assert page.count(PAPER_NOTE.capitalize()) == 4
    # Table I's TanDepth row on UAVid Germany, as printed in the paper.
    assert "| UAVid Germany | Depth Anything | tandepth | **0.031** | **0.143** | **2.800** |" in md


def test_shipped_synthetic_board_comes_from_the_demo(entries):
    """The repository's leaderboard carries the demo's results on the built synthetic scenes:
    every preset's scenes, both model presets, every demo method, with the reproducing command."""
    from uavid3d.demo import DEMO_METHODS, DEMO_MODELS, DEMO_PRESETS

    syn = [e for e in entries if e.get("board") == "synthetic"]
    assert syn and all(e["source"] == "uavid3d" and e["command"].startswith("uavid3d demo ") for e in syn)
    scenes = {e["dataset"] for e in syn}
    assert {s.rsplit("-", 1)[0] for s in scenes} == set(DEMO_PRESETS)
    assert {e["model"] for e in syn} == set(DEMO_MODELS)
    for e in syn:
        assert {r["scaling"] for r in e["results"]} == set(DEMO_METHODS), e["id"]
        for r in e["results"]:
            assert r["n_scaled"] == r["n_frames"] > 0 and 0 < r["metrics"]["abs_rel"] < 1, (e["id"], r)


def test_shipped_readme_and_page_are_rendered_from_the_entries(entries, tmp_path):
    shutil.copytree(LB / "entries", tmp_path / "entries")
    md, page = render(tmp_path)
    assert md.read_text() == (LB / "README.md").read_text(), "run `uavid3d leaderboard render`"
    assert page.read_text() == (LB / "index.html").read_text(), "run `uavid3d leaderboard render`"


def test_page_has_no_network_resources(entries):
    page = render_html(entries)
    assert "Content-Security-Policy" in page and "default-src 'none'" in page
    for pat in (r"""(?:src|href)\s*=\s*["']?(?:https?:)?//""", r"url\(", r"@import", r"<link\b",
                r"<iframe\b", r"<img\b[^>]*src=[\"'](?!data:)"):  # fmt: skip
        assert not re.search(pat, page, re.I), pat
    # The only URL-looking text is the SVG namespace, which is an identifier, not a fetch.
    assert set(re.findall(r"https?://[^\s\"'<>]+", page)) <= {"http://www.w3.org/2000/svg"}


def test_entry_checks_and_html_escaping(entries):
    e = entry_from_results([{"scene": "s<script>", "method": "tandepth", "abs_rel": 0.1}],
                           model="m</td><script>alert(1)</script>", command="uavid3d evaluate ...")  # fmt: skip
    page = render_html(entries + [e])
    assert "<script>alert(1)</script>" not in page and "&lt;script&gt;alert(1)" in page
    bad = dict(e, results=[{"scene": "s", "scaling": "x", "metrics": {"abs_rel": float("nan")}}])
    assert any("finite" in p for p in check_entry(bad))
    assert any("paper entries need" in p for p in check_entry(dict(e, source="paper")))
    with pytest.raises(InputError, match="lack \\['model'\\]"):
        entry_from_results([{"scene": "s", "method": "m", "abs_rel": 0.1}], command="c")


def _fake_eval(tmp_path):
    """A real `uavid3d evaluate` run on a tiny fake dataset."""
    from uavid3d.bench.evaluate import evaluate
    from uavid3d.data.fake import make_fake_dataset
    from uavid3d.store import read_dataset

    gt = make_fake_dataset(tmp_path / "gt", scenes=("alpha", "beta"), frames_per_sequence=2,
                           size=(16, 32), sparse_every=0)  # fmt: skip
    pred = tmp_path / "pred"
    pred.mkdir()
    rng = np.random.default_rng(0)
    for sc in read_dataset(gt)[1]:
        for r in sc.frames:
            d = sc.load_depth(r.frame_id)
            np.save(pred / f"{r.frame_id}.npy", (1.0 / np.maximum(d, 1) * rng.uniform(0.9, 1.1, d.shape)).astype(np.float32))
    out = tmp_path / "out"
    evaluate(gt, pred, ["reference-lsq", "reference-median"], out, command=["uavid3d", "evaluate", "--data", "gt"])
    return out


def test_add_evaluate_output_then_render(tmp_path):
    pytest.importorskip("uavid3d.bench.evaluate", reason="uavid3d.bench.evaluate (issue 4) not in this tree")
    out = _fake_eval(tmp_path)
    lb = tmp_path / "lb"
    with pytest.raises(InputError, match="--model"):
        add_entry(out, lb)
    dst = add_entry(out, lb, model="Depth Anything (simulated)", board="synthetic")
    e = json.loads(dst.read_text())
    assert e["source"] == "uavid3d" and e["command"] == "uavid3d evaluate --data gt"
    assert e["protocol_version"] == PROTOCOL_VERSION and e["uavid3d_version"] and e["date"]
    assert {(r["scene"], r["scaling"]) for r in e["results"]} == {
        (s, m) for s in ("alpha", "beta") for m in ("reference-lsq", "reference-median")}
    assert all(r["n_frames"] == 2 and r["n_failed"] == 0 for r in e["results"])
    with pytest.raises(InputError, match="exists"):
        add_entry(out, lb, model="Depth Anything (simulated)", board="synthetic")
    shutil.copytree(LB / "entries", lb / "entries", dirs_exist_ok=True)
    md, _ = render(lb)
    text = md.read_text()
    # Computed boards come before the paper's tables; counts are shown.
    assert text.index("## synthetic") < text.index("## Paper, Table I")
    assert "| alpha | Depth Anything (simulated) | *reference-lsq* |" in text and "| Frames | Unscaled | Fallback |" in text


def test_own_frames_share_and_metrics_on_the_board(tmp_path):
    """The frames a method scaled itself: from evaluate's n_own and own metrics into the entry,
    the Markdown and the HTML; entries made before n_own have it as frames - unscaled - fallback."""
    pytest.importorskip("uavid3d.bench.evaluate")
    out = _fake_eval(tmp_path)
    summary = json.loads((out / "summary.json").read_text())
    e = json.loads(add_entry(out, tmp_path / "lb", model="m", board="synthetic").read_text())
    r = next(x for x in e["results"] if (x["scene"], x["scaling"]) == ("alpha", "reference-lsq"))
    own = summary["alpha"]["reference-lsq"]["own"]
    assert r["n_own"] == 2 and r["own_metrics"]["abs_rel"] == own["abs_rel"]
    md, page = render(tmp_path / "lb")
    assert "| Frames | Unscaled | Fallback | Own | Own AbsRel↓ |" in md.read_text()
    assert f"| 2 | 0 |  | 100% | {own['abs_rel']:.3f} |" in md.read_text()
    assert f'<td class="num" data-v="100">100%</td><td class="num" data-v="{own["abs_rel"]:.3f}">' in page.read_text()
    from uavid3d.bench.leaderboard_render import own_frames

    assert own_frames({"n_frames": 10, "n_failed": 1, "n_fallback": 3}) == 6
    bad = {**e, "results": [{**r, "own_metrics": {"abs_rel": float("nan")}}]}
    assert any("metric abs_rel must be a finite number" in p for p in check_entry(bad))


def test_cli_add_and_render(tmp_path, capsys):
    pytest.importorskip("uavid3d.bench.evaluate", reason="uavid3d.bench.evaluate (issue 4) not in this tree")
    out = _fake_eval(tmp_path)
    p = argparse.ArgumentParser()
    register(p.add_subparsers())
    lb = tmp_path / "lb"
    args = p.parse_args(["leaderboard", "add", str(out / "summary.json"), "--dir", str(lb),
                         "--model", "m", "--command", "uavid3d evaluate ...", "--id", "run1", "--render"])  # fmt: skip
    assert args.func(args) == 0
    assert (lb / "entries" / "run1.json").is_file() and (lb / "index.html").is_file()
    args = p.parse_args(["leaderboard", "render", "--dir", str(tmp_path / "empty")])
    with pytest.raises(InputError, match="no entries"):
        args.func(args)


# -- headless Chromium ---------------------------------------------------------------------------


@needs_chromium
def test_chromium_renders_and_sorts_the_table(entries, tmp_path):
    shutil.copytree(LB / "entries", tmp_path / "entries")
    _, page = render(tmp_path)
    static = _Tables()
    static.feed(page.read_text())
    tid = next(t for t in static.tables if "table-I" in t and "table-II" not in t)
    col = static.tables[tid]["head"].index("RMSE↓")
    res = _chromium(tmp_path, "--dump-dom", f"{page.as_uri()}#sort={tid}:{col}:desc")
    assert res.returncode == 0, res.stderr[-2000:]
    dom = _Tables()
    dom.feed(res.stdout)
    assert dom.body.get("data-ready") == "1", "the page's script did not run"
    t = dom.tables[tid]
    assert t["attrs"].get("data-sorted") == f"{col}:desc"
    rmse = [float(r[col]) for r in t["rows"]]
    assert len(rmse) == 20 and rmse == sorted(rmse, reverse=True)
    # The rendered rows are the entry's numbers: the worst RMSE of Table I is Chilia / Fixed.
    top = t["rows"][0]
    assert top[:3] == ["UFO Depth Chilia", "Depth Anything", "fixed"] and top[col] == "67.528"
    table1 = next(e for e in entries if e["id"] == "paper-table-1")
    shown = {(r[0], r[1], r[2]): r[3:3 + 10] for r in t["rows"]}
    for r in table1["results"]:
        assert shown[(r["scene"], r["model"], r["scaling"])] == [f"{r['metrics'][k]:.3f}" for k in FULL]
    # Every board is there, with its plots.
    assert len(dom.tables) == len({e.get("board") for e in entries})
    assert res.stdout.count("<svg") >= 2 * 4


@needs_chromium
def test_chromium_screenshot(tmp_path):
    shutil.copytree(LB / "entries", tmp_path / "entries")
    _, page = render(tmp_path)
    shot = tmp_path / "shot.png"
    res = _chromium(tmp_path, "--window-size=1400,1800", "--hide-scrollbars", f"--screenshot={shot}", page.as_uri())
    assert res.returncode == 0, res.stderr[-2000:]
    data = shot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 50_000
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[:2] == (1800, 1400) and img.std() > 10  # not a blank page
