"""``uavid3d perf --build``: the build cost curve on the tiny preset at two sizes with the global
mapper. Its figures are checked against the builds' own records and against an independent
computation from the published frames.csv vs the synthetic gt/; the rerun (through the CLI,
``--json``) must reuse every build."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uavid3d.errors import InputError

SIZES = (6, 8)  # frames per scene: tiny-a has two sequences (3 and 4 frames each)
ARGS = dict(preset="tiny", sizes=SIZES, mappers=("global",), size=(96, 192), seed=0)


@pytest.fixture(scope="module")
def curve(tmp_path_factory):
    from uavid3d.perf.build_curve import build_curve

    out = tmp_path_factory.mktemp("curve")
    return out, build_curve(out, **ARGS)


def _centres(scene_dir: Path) -> dict[str, np.ndarray]:
    """Camera centres (world frame, global shift added back) of a canonical frames.csv."""
    from scipy.spatial.transform import Rotation

    shift = np.asarray(json.loads((scene_dir / "scene.json").read_text())["global_shift"], float)
    out = {}
    with open(scene_dir / "frames.csv", newline="") as f:
        for r in csv.DictReader(f):
            R = Rotation.from_quat([float(r[k]) for k in ("qx", "qy", "qz", "qw")]).as_matrix()
            t = np.array([float(r[k]) for k in ("tx", "ty", "tz")])
            out[r["frame_id"]] = -R.T @ t + shift
    return out


def _row(res, frames):
    return next(r for r in res["rows"] if r["frames"] == frames)


def test_stage_seconds_are_the_records(curve):
    out, res = curve
    assert res["stages"] == ["frames", "sfm", "georeg", "sparse", "dense", "publish"]
    for n in SIZES:
        r = _row(res, n)
        assert r["complete"] and r["frames_per_sequence"] == n // 2
        wd = Path(r["workdir"])
        for stage, fig in r["stages"].items():
            rec = json.loads((wd / "build" / "tiny-a" / "records" / f"{stage}.json").read_text())
            assert fig["seconds"] == rec["seconds"] and fig["status"] == "built"
            # a fresh process per stage, measured from its own start: the stage's code loads
            # after start_mb was taken
            assert 0 < fig["start_mb"] < fig["peak_mb"] == max(fig["self_mb"], fig["children_mb"])
        assert r["whole_s"] == pytest.approx(
            sum(f["seconds"] for f in r["stages"].values()), abs=1e-6
        )
        assert r["whole_s_per_frame"] == pytest.approx(r["whole_s"] / n)
        sfm = json.loads((wd / "build" / "tiny-a" / "sfm" / "sfm.json").read_text())
        assert sfm["conf"]["mapper"] == "global"
        raw = out / "raw" / f"tiny-96x192-s0-f{n // 2}-tiny-a"
        assert (raw / "world.json").exists()
        # only the built scene's sequences are rendered (tiny-a: seq1, seq2; not tiny-b's seq3)
        assert sorted(p.name for p in (raw / "sequences").iterdir() if p.is_dir()) == ["seq1", "seq2"]


def test_registration_and_camera_errors_match_the_published_scene(curve):
    out, res = curve
    for n in SIZES:
        r = _row(res, n)
        built = _centres(Path(r["workdir"]) / "dataset" / "tiny-a")
        gt = _centres(out / "raw" / f"tiny-96x192-s0-f{n // 2}-tiny-a" / "gt" / "tiny-a")
        assert len(gt) == n
        e = np.array([np.linalg.norm(c - gt[fid]) for fid, c in built.items()])
        assert r["registered"] == len(built) and r["registered_fraction"] == pytest.approx(
            len(built) / n
        )
        ce = r["camera_error_m"]
        assert ce["median"] == pytest.approx(np.median(e), abs=1e-6)
        assert ce["p90"] == pytest.approx(np.percentile(e, 90), abs=1e-6)
        assert ce["max"] == pytest.approx(e.max(), abs=1e-6)


def test_json_markdown_and_png_agree(curve):
    out, res = curve
    assert json.loads((out / "build_curve.json").read_text()) == json.loads(json.dumps(res))
    md = (out / "build_curve.md").read_text()
    for n in SIZES:
        r = _row(res, n)
        lines = [ln for ln in md.splitlines() if ln.startswith(f"| global | {n} |")]
        assert len(lines) == 2  # the cost table and the memory table
        cost = [c.strip() for c in lines[0].strip("|").split("|")]
        want = [f"{r['stages'][s]['seconds'] / n:.3f}" for s in res["stages"]] + [
            f"{r['whole_s_per_frame']:.3f}"
        ]
        assert cost[2:9] == want
        cpu = sum(f["cpu_s"] for f in r["stages"].values()) / n
        assert cost[9] == f"{cpu:.3f}"
        assert cost[10].startswith(f"{r['registered']}/{n} ")
        assert cost[11:14] == [f"{r['camera_error_m'][k]:.3f}" for k in ("median", "p90", "max")]
        mem = [c.strip() for c in lines[1].strip("|").split("|")]
        assert mem[2:] == [f"{r['stages'][s]['peak_mb']:.0f}" for s in res["stages"]] + [
            f"{r['peak_mb']:.0f}"
        ]
    s = res["summary"]["global"]
    assert (s["ref_frames"], s["top_frames"]) == (6, 8)  # 48 is not among the sizes: the smallest
    assert s["ratio"] == pytest.approx(
        _row(res, 8)["whole_s_per_frame"] / _row(res, 6)["whole_s_per_frame"]
    )
    cpu = [sum(f["cpu_s"] for f in _row(res, k)["stages"].values()) / k for k in (8, 6)]
    assert s["cpu_ratio"] == pytest.approx(cpu[0] / cpu[1])
    assert re.search(rf"at 8 frames / at 6 frames = {s['ratio']:.2f} in wall seconds, "
                     rf"{s['cpu_ratio']:.2f} in CPU seconds", md)  # fmt: skip
    import matplotlib.image

    img = matplotlib.image.imread(out / "build_curve.png")
    assert img.ndim == 3 and img.shape[0] > 400 and img.shape[1] > 600 and img.std() > 0


def test_rerun_through_the_cli_reuses_every_build(curve):
    out, res = curve
    cmd = [sys.executable, "-m", "uavid3d", "-q", "perf", "--build", "--json", "--out", str(out), "--preset", "tiny",
           "--size", "96x192", "--sizes", ",".join(map(str, SIZES)), "--mappers", "global"]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    again = json.loads(p.stdout)
    for a, b in zip(res["rows"], again["rows"], strict=True):
        assert {s: f["status"] for s, f in b["stages"].items()} == dict.fromkeys(
            res["stages"], "cached"
        )
        for s in res["stages"]:  # the kept figures of the builds, not those of this run
            assert b["stages"][s]["seconds"] == a["stages"][s]["seconds"]
            assert b["stages"][s]["peak_mb"] == a["stages"][s]["peak_mb"]
        assert b["camera_error_m"] == a["camera_error_m"]


def test_bad_sizes_mappers_and_presets_are_input_errors(tmp_path):
    from uavid3d.perf.build_curve import build_curve, curve_recipe

    with pytest.raises(InputError, match="do not split into 2 sequences"):
        build_curve(tmp_path, **{**ARGS, "sizes": (7,)})
    with pytest.raises(InputError, match="unknown mapper 'hybrid'"):
        build_curve(tmp_path, **{**ARGS, "mappers": ("hybrid",)})
    with pytest.raises(InputError, match="no recipe for preset 'nope'"):
        build_curve(tmp_path, **{**ARGS, "preset": "nope"})
    assert not any(tmp_path.iterdir())  # refused before any work
    assert curve_recipe("tiny", tmp_path, (96, 192), "incremental").sfm.mapper == "incremental"


def test_memory_guard_stops_a_stage_and_the_curve_goes_on(curve, tmp_path):
    """A limit below what a stage's process holds (~200 MB once pycolmap is loaded) stops the
    first stage; the point is reported failed, with the guard's reason, and nothing is kept."""
    from uavid3d.perf.build_curve import build_curve

    res = build_curve(tmp_path, **{**ARGS, "sizes": (8,)}, memory_limit_mb=120)
    (r,) = res["rows"]
    assert r["status"] == "failed" and not r["complete"] and r["stages"] == {}
    assert r["error"].startswith("frames: stopped by the memory guard: its processes hold ")
    assert "> the limit of 120 MB" in r["error"]
    assert not (Path(r["workdir"]) / "build" / "tiny-a" / "records" / "frames.json").exists()
    assert res["memory_guard"] == {"limit_mb": 120, "reserve_mb": 1500.0}
    # and the unlimited curve's sampled tree memory is of the same order as the processes' peaks
    _, full = curve
    for r in full["rows"]:
        for f in r["stages"].values():
            assert 0.5 * f["peak_mb"] <= f["sampled_tree_mb"] <= 1.05 * f["peak_mb"] + 1


def test_a_curve_run_until_before_georeg_reports_no_camera_verdict():
    """Rows without camera figures (``--until frames``): the ratios are measured, the
    registration and camera targets are 'not measured' rather than failed (the summary once
    said 'registered 0.0 %' of a curve that ran no SfM)."""
    from uavid3d.perf.build_curve import summarize
    from uavid3d.perf.build_plot import target_lines

    def row(n, wall, cpu):
        return {"mapper": "global", "frames": n, "complete": True, "whole_s_per_frame": wall / n,
                "stages": {"frames": {"seconds": wall, "cpu_s": cpu}}}  # fmt: skip

    rows = [row(48, 6.0, 9.0), row(96, 18.0, 9.0)]
    s = summarize(rows)["global"]
    assert s["ratio"] == pytest.approx(1.5) and s["cpu_ratio"] == pytest.approx(0.5)
    assert s["targets"] == {"ratio_at_most_2": True, "cpu_ratio_at_most_2": True,
                            "registered_at_least_95pct": None, "all_centres_within_0.1m": None}  # fmt: skip
    (line,) = target_lines({"summary": {"global": s}, "rows": rows})
    assert "1.50 in wall seconds, 0.50 in CPU seconds" in line
    assert "registered - % at 96 (>= 95 %: not measured)" in line and "0.0 %" not in line


def test_fusion_upsample_reaches_the_dense_stage_of_every_point(curve):
    """``--fusion-upsample 1`` (what fits 384 frames in memory): the stage processes build the
    recipe with it (the dense record's parameters say 1 where the recipe's default is 2), in a
    workdir of its own, and the tables say so; a value below 1 is refused before any work."""
    from uavid3d.perf.build_curve import build_curve

    out, full = curve
    res = build_curve(out, **{**ARGS, "sizes": (6,)}, fusion_upsample=1)
    (r,) = res["rows"]
    assert r["complete"] and r["workdir"].endswith("-n6-fu1") and res["fusion_upsample"] == 1

    def dense(row):
        rec = json.loads((Path(row["workdir"]) / "build" / "tiny-a" / "records" / "dense.json").read_text())
        return rec["key_parts"]["params"]["conf"]["fusion_upsample"], rec["summary"]["cloud_points"]

    (fu1, pts1), (fu2, pts2) = dense(r), dense(_row(full, 6))
    assert (fu1, fu2) == (1, 2) and pts1 < pts2  # fewer fused points on the image grid
    assert "dense.fusion_upsample 1" in (out / "build_curve.md").read_text()
    with pytest.raises(InputError, match="--fusion-upsample"):
        build_curve(out / "bad", **ARGS, fusion_upsample=0)
    assert not (out / "bad").exists()
