"""`uavid3d reproduce` on the tiny synthetic preset: Tables I-V with the paper's values beside
ours, Fig. 3 and Fig. 6, the CSF timing, resume by experiment, and the report as HTML tables in
headless Chromium's DOM."""

from __future__ import annotations

import json
import re

import pytest
from html_support import HtmlTables, needs_chromium
from html_support import chromium as _chromium
from test_leaderboard import _latex_rows, _paper

from uavid3d.bench.paper import paper_table
from uavid3d.bench.reproduce import EXPERIMENTS, run_experiment
from uavid3d.cli import main

EXPERIMENT_DIRS = ["calibration", *(e.name for e in EXPERIMENTS), "csf-timing", "fig-3", "fig-6"]


def _parse(text: str) -> dict:
    """id -> every row of each <table> (cell texts), the header row first."""
    p = HtmlTables()
    p.feed(text)
    return {k: ([t["head"]] if t["head"] else []) + t["rows"] for k, t in p.tables.items()}


def _mtimes(out) -> dict:
    return {d: (out / d / "record.json").stat().st_mtime_ns for d in EXPERIMENT_DIRS}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    argv = ["reproduce", "--out", str(out), "--presets", "tiny", "--frames", "4", "--size", "96x192"]
    assert main(argv) == 0
    return out, argv


def _rows(tables, numeral):
    return tables[f"table-{numeral}"]


def test_report_has_the_five_tables_with_the_papers_values(run):
    out, _ = run
    tables = _parse((out / "report.html").read_text())
    for numeral in ("I", "II", "III", "IV", "V"):
        rows = _rows(tables, numeral)
        head = rows[0]
        assert head[0] == "Scaling" and "AbsRel paper" in head and "RMSE paper" in head
        data = [r for r in rows[1:] if len(r) == len(head)]
        assert data, numeral
        col = head.index("AbsRel paper")
        assert any(re.fullmatch(r"0\.\d{3}", r[col]) for r in data), f"Table {numeral}: no paper value"
        assert all(re.fullmatch(r"0\.\d{3}", r[head.index("AbsRel")]) for r in data), numeral
    # Table I: TanDepth beside the paper's UAVid Germany TanDepth (AbsRel 0.031, RMSE 2.800)
    t1 = _rows(tables, "I")
    tan = next(r for r in t1 if r[0] == "TanDepth")
    assert tan[t1[0].index("AbsRel paper")] == "0.031" and tan[t1[0].index("RMSE paper")] == "2.800"
    assert "tandepth-fast (variant)" in [r[0] for r in t1]
    # Table III: none / CSF / semantic, beside the paper's Germany semantic-subset rows
    t3 = _rows(tables, "III")
    labels = [r[0] for r in t3 if len(r) == len(t3[0])][1:4]
    assert labels == ["None (tandepth:use_csf=false)", "CSF (tandepth)",
                      "Semantic Road + Low veg. (tandepth:semantic=true)"]  # fmt: skip
    assert [r[t3[0].index("AbsRel paper")] for r in t3[2:5]] == ["0.044", "0.031", "0.030"]
    sem = t3[4]
    assert sem[t3[0].index("own/frames")].startswith("8/8"), "the tiny GT carries semantic labels"
    # Table V: the four densities with the paper's values
    t5 = _rows(tables, "V")
    assert [r[0] for r in t5[2:6]] == ["Original", "0.005 pts/m^2", "0.05 pts/m^2", "0.5 pts/m^2"]
    assert [r[t5[0].index("AbsRel paper")] for r in t5[2:6]] == ["0.051", "0.049", "0.048", "0.049"]
    # densification gives TanDepth more anchors than the raw 30 m GDEM grid
    anchors = [float(r[t5[0].index("anchors/frame (own)")].replace("-", "0")) for r in t5[2:6]]
    assert anchors[0] < anchors[1] < anchors[2] < anchors[3]
    md = (out / "report.md").read_text()
    for numeral in ("I", "II", "III", "IV", "V"):
        assert f"### Table {numeral}:" in md


def test_figures_and_csf_timing(run):
    out, _ = run
    for png in ("fig-3/fig3.png", "fig-6/fig6.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    frames = json.loads((out / "fig-3" / "analysis.json").read_text())["frames"]
    assert len(frames) == 12 and all(0.5 < f["coverage"] <= 1 and f["agl_m"] > 0 for f in frames)
    t = json.loads((out / "csf-timing" / "timing.json").read_text())
    assert t["frames"] and t["median_ms"]["full"] > 0 and t["median_ms"]["64x128"] > 0
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64") >= 2 and "CSF timing" in html
    assert "<pre>" not in html  # tables are tables


def test_resume_skips_finished_experiments_and_redoes_a_deleted_one(run):
    import shutil

    out, argv = run
    before = _mtimes(out)
    assert main(argv) == 0
    assert _mtimes(out) == before, "a second run recomputed a finished experiment"
    shutil.rmtree(out / "table-3-ground")
    assert main(argv) == 0
    after = _mtimes(out)
    assert after["table-3-ground"] != before["table-3-ground"]
    assert {k: v for k, v in after.items() if k != "table-3-ground"} == \
        {k: v for k, v in before.items() if k != "table-3-ground"}  # fmt: skip


def test_an_interrupted_experiment_leaves_the_finished_one(tmp_path):
    assert run_experiment(tmp_path, "x", {"a": 1}, lambda d: (d / "f.txt").write_text("1") and None)
    assert not run_experiment(tmp_path, "x", {"a": 1}, lambda d: pytest.fail("rerun"))

    def broken(d):
        (d / "f.txt").write_text("partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_experiment(tmp_path, "x", {"a": 2}, broken)
    assert (tmp_path / "x" / "f.txt").read_text() == "1"  # the finished one is intact
    assert run_experiment(tmp_path, "x", {"a": 2}, lambda d: (d / "f.txt").write_text("2") and None)
    assert (tmp_path / "x" / "f.txt").read_text() == "2"


def test_usage_errors(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--data", str(tmp_path)]) == 2
    assert main(["reproduce", "--out", str(tmp_path), "--pred", str(tmp_path)]) == 2
    assert "--pred needs --data" in capsys.readouterr().err


def test_table_v_matches_the_paper_latex():
    paper = _paper()
    if paper is None:
        pytest.skip("the paper's LaTeX is not beside this checkout")
    e = paper_table(5)
    rows = _latex_rows(paper.read_text(), e["latex_label"])
    assert len(rows) == 4
    for tex, res in zip(rows, e["results"], strict=True):
        assert re.sub(r"\\textbf\{(.*)\}", r"\1", tex[0]).strip() == res["label"]
        assert [float(re.search(r"\d+\.\d+", c).group(0)) for c in tex[1:]] == \
            [res["metrics"][k] for k in e["metrics"]]  # fmt: skip


@needs_chromium
def test_the_report_renders_in_chromium_with_html_tables(run, tmp_path):
    out, _ = run
    res = _chromium(tmp_path, "--dump-dom", (out / "report.html").as_uri())
    assert res.returncode == 0, res.stderr[-2000:]
    dom = _parse(res.stdout)
    for numeral in ("I", "II", "III", "IV", "V"):
        rows = dom[f"table-{numeral}"]
        assert rows[0][0] == "Scaling" and len(rows) > 3
    assert "csf-timing" in dom and "experiments" in dom
