"""`uavid3d demo --quick` end to end: synth -> build -> calibrate -> evaluate -> leaderboard."""

import json

import pytest

from uavid3d.demo import DEMO_METHODS, run_demo
from uavid3d.store import verify


@pytest.mark.slow
def test_quick_demo_runs_the_whole_chain(tmp_path):
    report = run_demo(tmp_path, quick=True)
    assert report.exists() and report.stat().st_size > 1000
    html = report.read_text()
    assert "data:image/png;base64" in html  # error maps inlined, no external resources
    # the QA table names each built scene with its dense back-end
    from uavid3d.mvs.stage import resolve_conf

    assert "dense back-end" in html and resolve_conf("auto")["backend"] in html
    built = sorted((tmp_path / "build").glob("*/dataset/*/MANIFEST.json"))
    assert built, "the demo must build scenes through the pipeline"
    for m in built:
        assert verify(m.parent) == []
    for model in ("da-like", "ssl-like"):
        for scene_dir in (tmp_path / "eval" / model).iterdir():
            summary = json.loads((scene_dir / "summary.json").read_text())
            (scene,) = summary
            assert set(DEMO_METHODS) <= set(summary[scene])
            # the evaluation ran on the built dataset, not on the synthetic ground truth
            proto = json.loads((scene_dir / "protocol.json").read_text())
            assert "/build/" in json.dumps(proto)
    lb = (tmp_path / "leaderboard" / "index.html").read_text()
    assert "demo-da-like" in lb or "da-like" in lb
    # a second run resumes from what is there
    assert run_demo(tmp_path, quick=True) == report
    # the report's timings include the whole run (its paper experiments too)
    assert "whole demo" in report.read_text() and "report: paper experiments" in report.read_text()
    # `uavid3d perf --demo-evaluation`: the phase again in both configurations, on this folder
    from uavid3d.perf.evaluation import ISSUE_METHODS, demo_evaluation_phase

    fig = demo_evaluation_phase(tmp_path, workers=2)
    n_scenes = len(built)
    assert len(fig["scenes"]) == n_scenes and fig["models"] == ["da-like", "ssl-like"]
    assert fig["identical_rows"] and fig["shared_rows"] > 0
    assert fig["shared_methods"] == [m for m in ISSUE_METHODS if m in DEMO_METHODS]
    assert fig["issue_s"] > 0 and fig["now_s"] > 0
