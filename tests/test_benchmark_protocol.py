"""The benchmark owns the protocol (issue 13): a submission names methods from
leaderboard/protocol.yaml, the benchmark calibrates on the submission's val predictions and
scores its test frames, with the same numbers as `uavid3d calibrate` + `uavid3d evaluate` run by
hand; the results folder is never a foreign one and is replaced only by a complete result.
Real components: the built tiny dataset (conftest), its GDEM, real submissions on disk."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from uavid3d import PROTOCOL_VERSION
from uavid3d.bench.protocol import default_params, load_protocol
from uavid3d.bench.submission import evaluate_submission
from uavid3d.bench.submission_format import write_submission
from uavid3d.bench.submission_score import MARKER
from uavid3d.cli import main
from uavid3d.data import UAVid3D
from uavid3d.errors import InputError
from uavid3d.scaling import list_methods, method_info

ONLINE = ["fixed", "camera-height", "tandepth", "tandepth-robust", "tandepth-temporal"]
META = {"method": "sim", "model": "da-like", "prediction_kind": "relative-disparity",
        "protocol_version": PROTOCOL_VERSION}  # fmt: skip


@pytest.fixture(scope="module")
def bench(tiny_reference, tiny_world, tmp_path_factory):
    """The built tiny-a, val/test frame lists (two frames each) and the simulated predictions
    of the synthetic world: relative (da-like) and metric (GT depth x 1.07, invalid -> 80 m)."""
    gt = tiny_reference[0] / "dataset"
    tmp = tmp_path_factory.mktemp("bench")
    frames = UAVid3D(gt, split="all", kind="all", modalities=()).frames
    splits = tmp / "splits"
    splits.mkdir()
    half = len(frames) // 2
    for name, part in (("val", frames[:half]), ("test", frames[half:])):
        (splits / f"{name}_files.txt").write_text("".join(f"{s} {f}\n" for s, f in part))
    rel = {f"{s}/{f}": np.load(tiny_world / "predictions" / "da-like" / f"{f}.npy") for s, f in frames}
    ds = UAVid3D(gt, split="all", kind="all", modalities=("depth",))
    metric = {f"{x['scene']}/{x['frame']}": np.where(x["depth"][0] > 0, x["depth"][0] * 1.07, 80.0)
              .astype(np.float32) for x in ds}  # fmt: skip
    return {"gt": gt, "splits": splits, "tmp": tmp, "rel": rel, "metric": metric,
            "val": frames[:half], "test": frames[half:], "cache": tmp / "gdem-cache"}  # fmt: skip


def _by_split(preds: dict, frames, out: Path) -> Path:
    """Predictions of ``frames`` as `uavid3d evaluate --pred` reads them."""
    for s, f in frames:
        (out / s).mkdir(parents=True, exist_ok=True)
        np.save(out / s / f"{f}.npy", preds[f"{s}/{f}"])
    return out


def _untimed(summary) -> dict:
    return json.loads(json.dumps({s: {m: {k: v for k, v in e.items() if k != "mean_ms"}
                                      for m, e in by.items()} for s, by in summary.items()}))  # fmt: skip


def _tree(d: Path) -> dict:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}  # fmt: skip


def test_protocol_file_is_the_registry_defaults_and_versioned():
    p = load_protocol()
    assert p.version == PROTOCOL_VERSION and (p.calibration_split, p.score_split) == ("val", "test")
    assert set(p.methods) == set(list_methods()) - {"temporal"}  # the generic wrapper: a variant
    for name, params in p.methods.items():  # `uavid3d evaluate --methods NAME` runs these
        assert params == default_params(name), name


def test_submit_evaluate_equals_calibrate_plus_evaluate_by_hand(bench, capsys):
    b, tmp = bench, bench["tmp"]
    for model, preds, kind, methods in (
            ("da-like", b["rel"], "relative-disparity", ["reference-lsq", *ONLINE]),
            ("metric", b["metric"], "metric-depth", ["none", "fixed", "tandepth"])):  # fmt: skip
        sub = write_submission(tmp / f"{model}.zip", preds,
                               {**META, "model": model, "prediction_kind": kind, "scaling": methods})  # fmt: skip
        out = tmp / f"scored-{model}"
        assert main(["submit", "evaluate", str(sub), "--data", str(b["gt"]), "--splits",
                     str(b["splits"]), "--out", str(out), "--gdem-cache", str(b["cache"])]) == 0  # fmt: skip
        # By hand: calibrate on the val frames, evaluate the test frames with that calibration.
        val = _by_split(preds, b["val"], tmp / f"hand-{model}" / "val")
        test = _by_split(preds, b["test"], tmp / f"hand-{model}" / "test")
        cal = tmp / f"hand-{model}" / "calib.json"
        assert main(["calibrate", "--data", str(b["gt"]), "--pred", str(val), "--out", str(cal),
                     "--pred-kind", kind]) == 0  # fmt: skip
        assert main(["evaluate", "--data", str(b["gt"]), "--pred", str(test), "--methods", *methods,
                     "--calibration", str(cal), "--out", str(tmp / f"hand-{model}" / "res"),
                     "--pred-kind", kind, "--gdem-cache", str(b["cache"]), "--quiet"]) == 0  # fmt: skip
        got = json.loads((out / "summary.json").read_text())
        want = json.loads((tmp / f"hand-{model}" / "res" / "summary.json").read_text())
        assert _untimed(got) == _untimed(want)
        assert set(got["tiny-a"]) == set(methods) and got["tiny-a"]["fixed"]["n_frames"] == len(b["test"])
        rec = json.loads((out / "protocol.json").read_text())
        mine = json.loads(cal.read_text())
        bp = rec["benchmark_protocol"]
        assert bp["version"] == PROTOCOL_VERSION and bp["splits"] == ["test", "val"]
        assert (bp["calibration"]["scale"], bp["calibration"]["shift"]) == (mine["scale"], mine["shift"])
        assert json.loads((out / "calibration.json").read_text())["per_frame"] == mine["per_frame"]
        assert sorted(p.stem for p in (out / "predictions" / "tiny-a").glob("*.npy")) == [f for _, f in b["test"]]
    capsys.readouterr()
    metric = json.loads((tmp / "scored-metric" / "summary.json").read_text())["tiny-a"]["none"]
    assert metric["n_own"] == metric["n_scaled"] == len(b["test"]) and 0.06 < metric["abs_rel"] < 0.08


def test_own_frame_accounting_in_summary_and_table(bench):
    out = bench["tmp"] / "scored-da-like"
    summary = json.loads((out / "summary.json").read_text())["tiny-a"]
    for m, e in summary.items():
        fb = sum(e["fallbacks"].values())
        assert e["n_own"] == e["n_scaled"] - fb and e["own_share"] == e["n_own"] / e["n_frames"], m
        if e["n_own"] == e["n_scaled"]:
            assert e["own"]["abs_rel"] == pytest.approx(e["abs_rel"])
    table = (out / "table.md").read_text()
    assert "| own |" in table and "Over each method's own frames" in table
    assert f"Protocol {PROTOCOL_VERSION} (docs/protocol.md)" in table


def test_calibrating_methods_need_val_and_test_lists(bench):
    sub = write_submission(bench["tmp"] / "nosplit.zip", bench["rel"], {**META, "scaling": ["fixed"]})
    with pytest.raises(InputError, match="need a calibration.*'val' frames"):
        evaluate_submission(sub, bench["gt"], bench["tmp"] / "o-nosplit")  # no frame lists: all
    assert not (bench["tmp"] / "o-nosplit").exists()
    with pytest.raises(InputError, match="not in the benchmark protocol"):
        evaluate_submission(sub, bench["gt"], bench["tmp"] / "o2", methods=["tandepth:min_anchors=1"])
    assert all(method_info(n) for n in load_protocol().methods)


def _run_cli(*argv) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "uavid3d", *argv], capture_output=True, text=True,
                          timeout=300)  # fmt: skip


def test_out_must_be_absent_empty_or_an_earlier_result(bench, tmp_path):
    b = bench
    sub = write_submission(tmp_path / "s.zip", b["rel"], {**META, "scaling": ["reference-lsq"]})
    args = ["submit", "evaluate", str(sub), "--data", str(b["gt"]), "--splits", str(b["splits"])]
    foreign = tmp_path / "world"
    (foreign / "predictions" / "da-like").mkdir(parents=True)
    (foreign / "predictions" / "da-like" / "keep.npy").write_bytes(b"mine")
    afile = tmp_path / "notes.txt"
    afile.write_text("x")
    for target in (foreign, afile):
        before = _tree(tmp_path)
        r = _run_cli(*args, "--out", str(target))
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "refused, nothing changed" in r.stderr and _tree(tmp_path) == before
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main([*args, "--out", str(empty)]) == 0 and (empty / MARKER).is_file()
    assert main([*args, "--out", str(empty)]) == 0  # its own earlier result: replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "notes.txt", "s.zip", "world"]


def test_killed_scoring_leaves_previous_result_byte_identical(bench, tmp_path):
    b = bench
    sub = write_submission(tmp_path / "s.zip", b["rel"], {**META, "scaling": ONLINE})
    out = tmp_path / "out"
    args = ["submit", "evaluate", str(sub), "--data", str(b["gt"]), "--splits", str(b["splits"]),
            "--out", str(out), "--gdem-cache", str(b["cache"])]  # fmt: skip
    assert main(args) == 0
    before = _tree(out)
    p = subprocess.Popen([sys.executable, "-m", "uavid3d", *args], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)  # fmt: skip
    t0 = time.time()
    # Kill it once the benchmark calibrated: scoring has started in the staging folder.
    while not list(tmp_path.glob(".out.partial-*/calibration.json")) and time.time() - t0 < 120:
        assert p.poll() is None, "finished before it could be killed"
        time.sleep(0.005)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert _tree(out) == before
    # A failure (here: a method the protocol does not name) changes nothing either.
    assert main([*args[:-2], "--methods", "tandepth:csf.size=full"]) == 2
    assert _tree(out) == before
