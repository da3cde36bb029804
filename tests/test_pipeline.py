"""The stage runner: records, skipping, corrupt outputs, resume after SIGKILL at deterministic
points, the work-folder lock, --until / --rerun-from, and the executors (process pool and a
real Dask LocalCluster on loopback) giving the same MANIFEST as the local run."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from test_build_support import TINY_RECIPE, manifest, run_cli

from uavid3d.builder.executor import DaskExecutor, LocalExecutor, ProcessExecutor, make_executor
from uavid3d.builder.pipeline import KillHook, run_build, stage_names, workdir_lock
from uavid3d.errors import InputError
from uavid3d.store import read_scene, verify


def differing(m1: dict, m2: dict) -> list[str]:
    """Files whose checksums differ between two MANIFESTs (readable assertion messages)."""
    a, b = m1["files"], m2["files"]
    return [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def _square(x):
    return x * x


def test_executors_same_results_in_input_order():
    args = [(i,) for i in range(7)]
    want = [i * i for i in range(7)]
    done = []
    assert LocalExecutor().run_all(_square, args, on_done=lambda i, r: done.append(i)) == want
    assert sorted(done) == list(range(7))
    with ProcessExecutor(2) as ex:
        assert ex.run_all(_square, args) == want
        assert ex.run(_square, 5) == 25
    with pytest.raises(InputError, match="--scheduler"):
        make_executor("ftp://x")


def test_reference_build_is_published_and_verified(tiny_reference):
    wd, man = tiny_reference
    scene = read_scene(wd / "dataset" / "tiny-a", check=True)
    # 96x192 px frames: the orbit and the forward pass may not link, and the largest model is
    # the one kept (the others are reported).
    assert len(scene.frames) >= 4
    assert verify(wd / "dataset") == []
    f0 = scene.frames[0].frame_id
    assert {f"rgb/{f0}.png", f"depth/{f0}.png", "colmap/points3D.bin", "qa/report.json", "qa/histograms.png"} <= set(man["files"])
    recs = {p.stem for p in (wd / "build" / "tiny-a" / "records").glob("*.json")}
    assert recs == set(stage_names())
    assert not (wd / "dataset" / ".partial" / "tiny-a").exists()
    qa = json.loads((wd / "dataset" / "tiny-a" / "qa" / "report.json").read_text())
    assert qa["frames"]["registered"] == len(scene.frames) and qa["frames"]["total"] == 8
    assert set(qa["histograms"]) >= {"coverage", "agl_m", "median_m"}
    assert len(qa["sfm"]["models"]) >= 1 and qa["sfm"]["models"][0]["kept"]


def test_second_run_skips_everything(tiny_recipe, tiny_reference, tmp_path):
    wd = tmp_path / "w"
    shutil.copytree(tiny_reference[0], wd)
    res = run_build(tiny_recipe, wd)
    assert {s["status"] for s in res.stages.values()} == {"cached"}
    assert differing(manifest(wd), tiny_reference[1]) == []


def test_reading_the_sfm_database_keeps_the_build_cached(tiny_recipe, tiny_reference, tmp_path):
    """Opening a build's COLMAP database with SQLite (read-only) leaves -wal/-shm files beside
    it; that is no reason to rebuild SfM."""
    import sqlite3

    wd = tmp_path / "w"
    shutil.copytree(tiny_reference[0], wd)
    db = wd / "build" / "tiny-a" / "sfm" / "database.db"
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    assert con.execute("SELECT COUNT(*) FROM images").fetchone()[0] == 8
    con.close()
    assert db.with_name("database.db-wal").exists() and db.with_name("database.db-shm").exists()
    res = run_build(tiny_recipe, wd)
    assert {s["status"] for s in res.stages.values()} == {"cached"}
    assert differing(manifest(wd), tiny_reference[1]) == []


def test_corrupt_stage_output_is_detected_and_rebuilt(tiny_recipe, tiny_reference, tmp_path):
    wd = tmp_path / "w"
    shutil.copytree(tiny_reference[0], wd)
    pts = wd / "build" / "tiny-a" / "sfm" / "model" / "points3D.bin"
    pts.write_bytes(pts.read_bytes()[:-7] + b"garbage")
    depth = sorted((wd / "dataset" / "tiny-a" / "depth").glob("*.png"))[0]
    depth.write_bytes(b"\x89PNG broken")
    res = run_build(tiny_recipe, wd)
    st = {k: v["status"] for k, v in res.stages.items()}
    assert st["sfm"] == "built" and "outputs changed or corrupt (model/points3D.bin)" in res.stages["sfm"]["reason"]
    assert st["frames"] == "cached" and st["publish"] == "built"
    # The rebuilt SfM is byte-identical, so the stages after it stay valid.
    assert st["georeg"] == "cached" and st["sparse"] == "cached"
    assert differing(manifest(wd), tiny_reference[1]) == []


def test_until_and_rerun_from(tiny_recipe, tiny_reference, tmp_path):
    wd = tmp_path / "w"
    res = run_build(tiny_recipe, wd, until="sfm")
    assert list(res.stages) == ["frames", "sfm"]
    assert not (wd / "dataset" / "tiny-a").exists()
    res = run_build(tiny_recipe, wd, rerun_from="sparse")
    st = {k: v["status"] for k, v in res.stages.items()}
    assert st == {"frames": "cached", "sfm": "cached", "georeg": "built", "sparse": "built", "dense": "built",
                  "publish": "built"}  # fmt: skip
    res = run_build(tiny_recipe, wd, rerun_from="sparse")
    assert res.stages["georeg"]["status"] == "cached" and res.stages["sparse"]["status"] == "built"
    assert differing(manifest(wd), tiny_reference[1]) == []
    res = run_build(tiny_recipe, wd, overwrite=True)
    assert {s["status"] for s in res.stages.values()} == {"built"}
    assert differing(manifest(wd), tiny_reference[1]) == []
    with pytest.raises(InputError, match="--until: unknown stage 'mvs'"):
        run_build(tiny_recipe, wd, until="mvs")


def test_two_builders_are_refused(tiny_recipe, tmp_path):
    wd = tmp_path / "w"
    with workdir_lock(wd):
        with pytest.raises(InputError, match=r"\.lock: the work folder is in use by another build \(pid \d+"):
            run_build(tiny_recipe, wd)
    with workdir_lock(wd):  # released again
        pass


def test_stage_code_is_derived_from_imports(tiny_recipe, tmp_path, monkeypatch):
    """A stage's key hashes the modules its module imports, transitively (lazy imports inside
    functions too), found by walking the source: the dense stage reaches every uavid3d.mvs
    module it runs and uavid3d.project. Editing one of them changes that stage's key and not
    the key of a stage that does not import it."""
    from pathlib import Path

    from uavid3d import records
    from uavid3d.builder.pipeline import STAGES, Build

    dense = set(STAGES["dense"].modules())
    mvs = {f"uavid3d.mvs.{m}" for m in ("stage", "colmap_io", "views", "dense", "cpu", "cuda", "qa",
                                        "planesweep", "geometry")}  # fmt: skip
    assert mvs | {"uavid3d.builder.dense", "uavid3d.project"} <= dense
    assert "uavid3d.builder.publish" not in dense and "uavid3d.synth" not in dense
    assert "uavid3d.builder.sparse" in STAGES["publish"].modules()  # a lazy import in a function

    # A copy of the package: edit a module there and see which keys move.
    pkg = tmp_path / "uavid3d"
    shutil.copytree(Path(records.__file__).parent, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(records, "_PACKAGE", pkg)
    monkeypatch.setattr(records, "_CODE_CACHE", {})
    build = Build(tiny_recipe, tmp_path / "w", LocalExecutor(), KillHook(""))

    def codes():
        records._CODE_CACHE.clear()
        return {n: build.key(STAGES[n], {})["code"] for n in ("frames", "dense")}

    before = codes()
    (pkg / "mvs" / "views.py").write_text((pkg / "mvs" / "views.py").read_text() + "\n# edited\n")
    after = codes()
    assert after["dense"] != before["dense"] and after["frames"] == before["frames"]


def test_kill_hook_parses_points():
    k = KillHook("sfm:3")
    assert (k.stage, k.point) == ("sfm", "3")
    k.tick("frames")  # other stages do not count
    assert k.count == 0
    assert KillHook("").stage == ""


def test_killed_builds_resume_to_the_same_manifest(tiny_world, tiny_reference, tmp_path):
    """SIGKILL at points inside and between stages, each time restarting the same build; the
    final MANIFEST equals the uninterrupted build's, and nothing partial is ever published."""
    wd = tmp_path / "w"
    base = ["build", TINY_RECIPE, "--inputs", tiny_world, "--workdir", wd, "--scene", "tiny-a"]
    for point in ("frames:3", "sfm:2", "georeg:commit", "sparse:record", "dense:1", "dense:commit", "publish:4",
                  "publish:commit"):  # fmt: skip
        r = run_cli(*base, env_extra={"UAVID3D_KILL_AT": point})
        assert r.returncode == -9, (point, r.stderr[-2000:])
        # (inside COLMAP calls fd 2 goes to the build's colmap.log)
        colmap_log = wd / "build" / "tiny-a" / "logs" / "colmap.log"
        said = r.stderr + (colmap_log.read_text() if colmap_log.exists() else "")
        assert f"killing the build at {point}" in said
        scene = wd / "dataset" / "tiny-a"
        assert not scene.exists() or (scene / "MANIFEST.json").exists()
    r = run_cli(*base)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "frames     cached" in r.stdout and "sfm        cached" in r.stdout
    assert differing(manifest(wd), tiny_reference[1]) == []
    assert verify(wd / "dataset") == []


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_manifest(tiny_recipe, tiny_reference, tmp_path):
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:  # fmt: skip
        ex = DaskExecutor(client)
        assert ex.address.startswith("tcp://127.0.0.1:")
        res = run_build(tiny_recipe, tmp_path / "w", executor=ex)
        assert all(s["status"] == "built" for s in res.stages.values())
    assert differing(manifest(tmp_path / "w"), tiny_reference[1]) == []


@pytest.mark.slow
def test_dask_scheduler_address_and_process_pool(tiny_recipe, tiny_reference, tmp_path):
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:  # fmt: skip
        addr = cluster.scheduler_address.replace("tcp://", "dask://")
        run_build(tiny_recipe, tmp_path / "dask", scheduler=addr)
    assert differing(manifest(tmp_path / "dask"), tiny_reference[1]) == []
    run_build(tiny_recipe, tmp_path / "proc", scheduler="processes", workers=2)
    assert differing(manifest(tmp_path / "proc"), tiny_reference[1]) == []


def test_dense_stage_feeds_publish(tiny_reference):
    """The real dense stage (CPU plane sweep) runs between sparse and publish; frames of kind
    dense carry its labels, the others the sparse ones; the QA report names the back-end and
    holds the LiDAR roof check."""
    from uavid3d.mvs.stage import cuda_available
    from uavid3d.store import decode_depth_png, encode_depth_png

    wd, _ = tiny_reference
    assert stage_names() == ["frames", "sfm", "georeg", "sparse", "dense", "publish"]
    scene = read_scene(wd / "dataset" / "tiny-a")
    kinds = {f.frame_id: f.kind for f in scene.frames}
    assert sorted(set(kinds.values())) == ["dense", "sparse"]  # dense_every: 2
    build = wd / "build" / "tiny-a"
    qa = json.loads((scene.dir / "qa" / "report.json").read_text())
    assert qa["dense"]["backend"] == ("cuda-patchmatch" if cuda_available() else "cpu-planesweep")
    assert qa["dense"]["frames"] == sum(k == "dense" for k in kinds.values())
    roof = qa["dense"]["lidar_roof_check"]["point_to_surface"]
    assert roof["n"] > 0 and roof["median"] is not None
    assert scene.meta.extra["labels"]["dense"] == qa["dense"]["frames"]
    # georeferencing QA warnings travel into the report (the tiny world aligns to ~2.6 m)
    med = qa["georef"]["residuals"]["sfm_to_lidar_stable"]["median_m"]
    assert any("SfM->LiDAR median" in w for w in qa["georef"]["warnings"]) == (med > 1.0)
    for f in scene.frames:
        seq = f.frame_id.rsplit("_", 1)[0]
        src = build / ("dense" if f.kind == "dense" else "sparse") / "depth"
        src = src / seq / f"{f.frame_id}.npy" if f.kind == "dense" else src / f"{f.frame_id}.npy"
        want = np.load(src)
        got = scene.load_depth(f.frame_id)
        # the published PNG holds the label rounded to 1/64 m
        assert np.array_equal(got, decode_depth_png(encode_depth_png(want, 64.0), 64.0))
        if f.kind == "dense":
            assert (got > 0).mean() > 3 * max(1e-9, (np.load(build / "sparse" / "depth" / f"{f.frame_id}.npy") > 0).mean())


def test_dense_preset_none_keeps_sparse_labels(tiny_recipe, tiny_reference, tmp_path):
    import copy

    r = copy.deepcopy(tiny_recipe)
    r.dense.preset = "none"
    res = run_build(r, tmp_path / "w")
    assert res.stages["dense"]["summary"]["backend"] is None
    scene = read_scene(res.manifest.parent)
    assert {f.kind for f in scene.frames} == {"sparse"}
    assert json.loads((scene.dir / "qa" / "report.json").read_text())["dense"] is None


def test_failed_work_exits_1_with_one_line(tiny_world, tmp_path):
    """Frames without texture: SfM finds no model; the CLI says so in one line (no traceback)
    and exits 1 (work failed), not 2 (bad input); nothing is published."""
    import cv2

    world = tmp_path / "world"
    shutil.copytree(tiny_world, world)
    for img in (world / "sequences" / "seq3" / "Images").glob("*.png"):
        cv2.imwrite(str(img), np.full((96, 192, 3), 128, np.uint8))
    wd = tmp_path / "w"
    r = run_cli("build", TINY_RECIPE, "--inputs", world, "--workdir", wd, "--scene", "tiny-b")
    assert r.returncode == 1, r.stderr[-2000:]
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("uavid3d build: tiny-b: failed:") and "no features" in last, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert not (wd / "dataset" / "tiny-b").exists()


def test_check_build_command_reports_the_build_against_truth(tiny_world, tiny_reference, capsys):
    """`uavid3d check build BUILT GT` prints compare_to_gt's figures; registration agrees with
    the published QA report and the GT scene's own frame count."""
    from uavid3d.cli import main
    from uavid3d.perf.compare import compare_to_gt

    built, gt = tiny_reference[0] / "dataset" / "tiny-a", tiny_world / "gt" / "tiny-a"
    capsys.readouterr()
    assert main(["check", "build", str(built), str(gt)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == json.loads(json.dumps(compare_to_gt(built, gt)))
    qa = json.loads((built / "qa" / "report.json").read_text())
    assert out["built_frames"] == qa["frames"]["registered"]
    assert out["gt_frames"] == len(read_scene(gt).frames)
    assert out["registered_fraction"] == out["built_frames"] / out["gt_frames"]
