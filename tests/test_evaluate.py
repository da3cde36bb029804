"""calibrate + evaluate end to end on a tiny canonical dataset built here from analytic scenes
(ray-cast depth, exact), with a TanDEM-X-like GeoTIFF in EPSG:4326 with ellipsoidal heights
referenced from scene.json, and predictions that are per-frame affine warps of the GT
disparity with known (s_i, t_i) -- the truth for calibrate, and for who should win."""

from __future__ import annotations

import argparse
import csv
import json

import numpy as np
import pytest
import rasterio
from pyproj import Transformer
from rasterio.transform import from_origin

from uavid3d.bench import calibrate as calmod
from uavid3d.bench import evaluate as ev
from uavid3d.camera import Camera, look_at
from uavid3d.cli import evaluate as ev_cli
from uavid3d.errors import InputError
from uavid3d.metrics import METRIC_KEYS
from uavid3d.scaling.analytic import city, render, ssi_prediction
from uavid3d.store import FrameRecord, SceneMeta, SceneWriter, write_dataset_index

UTM = "EPSG:32632"
LON0, LAT0, ARC, N = 7.0, 52.0, 1 / 3600, 45.3
H, W = 64, 128
SCENES = {"flat": (0.0, 0.0), "slope": (0.0, 0.07)}


def _shift():
    x, y = Transformer.from_crs("EPSG:4326", UTM, always_xy=True).transform(
        LON0 + 40 * 1.5 * ARC, LAT0 + 30 * ARC
    )
    return (round(x, -2), round(y, -2), 0.0)


def frame_scales(i):
    return 0.01 * (1 + 0.25 * i), 0.002 * (1 - 0.3 * i)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    shift = _shift()
    cam = Camera.from_fov(72, W, H)
    pred_dir = root / "pred"
    pred_dir.mkdir()
    (pred_dir / "prediction.json").write_text(json.dumps({"kind": "relative-disparity"}))
    (root / "gdem").mkdir()
    to_w = Transformer.from_crs("EPSG:4326", UTM, always_xy=True)
    for sid, slope in SCENES.items():
        scene = city(5, n=25, extent=150, y0=10, slope=slope)
        # GeoTIFF: 1" x 1.5" posts, ellipsoidal = orthometric ground + N.
        tr = from_origin(LON0, LAT0 + 60 * ARC, 1.5 * ARC, ARC)
        jj, ii = np.meshgrid(np.arange(80) + 0.5, np.arange(60) + 0.5)
        lon, lat = tr.c + tr.a * jj, tr.f + tr.e * ii
        X, Y = to_w.transform(lon, lat)
        z = scene.ground_z(np.asarray(X) - shift[0], np.asarray(Y) - shift[1]) + N
        with rasterio.open(root / "gdem" / f"{sid}.tif", "w", driver="GTiff", height=60, width=80,
                           count=1, dtype="float32", crs="EPSG:4326", transform=tr,
                           nodata=-32767) as ds:  # fmt: skip
            ds.write(z.astype(np.float32), 1)
        meta = SceneMeta(sid, UTM, shift, "EGM2008", image_size=(H, W), depth_format="npy",
                         sources={"gdem": {"path": f"../gdem/{sid}.tif",
                                           "vertical_datum": "ellipsoidal",
                                           "vertical_offset_m": -N}})  # fmt: skip
        with SceneWriter(root, meta) as w:
            for i in range(4):
                C = np.array([5.0, -40.0 + 12 * i, 0.0])
                C[2] = float(scene.ground_z(C[0], C[1])) + 45.0
                T = look_at(C, C + [0.05, 1.0, -1.0])
                depth, _ = render(cam, T, scene)
                w.add_frame(FrameRecord(f"{sid}_{i:06d}", sid, i, "dense", cam, T, agl_m=45.0),
                            None, depth.astype(np.float32))  # fmt: skip
                s, t = frame_scales(i)
                np.save(pred_dir / f"{sid}_{i:06d}.npy", ssi_prediction(depth, scale=s, shift=t))
    write_dataset_index(root, list(SCENES), protocol_version="1.0")
    return root, pred_dir


def test_calibrate_is_the_pair_of_the_median_scale_frame(dataset, tmp_path):
    root, pred = dataset
    rec = calmod.calibrate(root, pred, tmp_path / "calib.json", scenes=["flat"])
    # 4 exact warps: the lower median scale is frame 1's, and the pair is frame 1's own.
    s1, t1 = frame_scales(1)
    assert rec["statistic"] == "median-frame" and rec["candidates"]["median-frame"]["frame"].endswith("_000001")
    assert rec["scale"] == pytest.approx(s1, rel=1e-5) and rec["shift"] == pytest.approx(t1, rel=1e-4)
    S = [frame_scales(i)[0] for i in range(4)]
    T = [frame_scales(i)[1] for i in range(4)]
    sep = rec["candidates"]["median-separate"]
    assert sep["scale"] == pytest.approx(np.median(S), rel=1e-5)
    assert sep["shift"] == pytest.approx(np.median(T), rel=1e-4)
    assert rec["n_frames"] == 4 and json.loads((tmp_path / "calib.json").read_text())["format"]


def test_evaluate_end_to_end(dataset, tmp_path):
    root, pred = dataset
    cal = tmp_path / "calib.json"
    calmod.calibrate(root, pred, cal, scenes=["flat"])
    out = tmp_path / "res"
    parser = argparse.ArgumentParser()
    ev_cli.register(parser.add_subparsers())
    a = parser.parse_args(["evaluate", "--data", str(root), "--pred", str(pred), "--methods",
                           "reference-lsq", "fixed", "camera-height", "tandepth",
                           "tandepth-robust", "--out", str(out), "--calibration", str(cal),
                           "--gdem-cache", str(tmp_path / "cache"), "--error-maps", "1",
                           "--quiet"])  # fmt: skip
    assert a.func(a) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == set(SCENES)
    for sid in SCENES:
        e = summary[sid]
        assert set(METRIC_KEYS) <= set(e["tandepth"])
        assert e["tandepth"]["n_frames"] == 4 and e["tandepth"]["n_scaled"] == 4
        assert e["tandepth"]["n_fallback"] == 0
        assert e["reference-lsq"]["abs_rel"] < 1e-5  # exact warps
        assert e["tandepth"]["abs_rel"] < 0.01
        assert e["fixed"]["abs_rel"] > 5 * e["tandepth"]["abs_rel"]  # scales vary per frame
    assert (
        summary["slope"]["camera-height"]["abs_rel"] > 3 * summary["slope"]["tandepth"]["abs_rel"]
    )
    rows = list(csv.DictReader((out / "per_frame.csv").open()))
    assert len(rows) == 2 * 4 * 5
    proto = json.loads((out / "protocol.json").read_text())
    assert proto["command"][:2] == ["uavid3d", "evaluate"] and "--calibration" in proto["command"]
    assert (
        "bilinear" in proto["protocol"]["resize"]
        and "1/max_depth" in proto["protocol"]["nonpositive_disparity"]
    )
    assert proto["calibration"]["scale"] > 0
    assert len(list((out / "error_maps").rglob("*.png"))) == 2 * 5
    table = (out / "table.md").read_text()
    assert "| Scene | Scaling | AbsRel |" in table and "*reference-lsq*" in table
    # The GeoTIFF was prepared once and cached; a second run reuses it.
    stores = list((tmp_path / "cache").glob("*/index.json"))
    assert len(stores) == 2
    before = [p.stat().st_mtime_ns for p in stores]
    ev.evaluate(root, pred, ["tandepth"], tmp_path / "res2", calibration=cal,
                gdem_cache=tmp_path / "cache", error_maps=0)  # fmt: skip
    assert [p.stat().st_mtime_ns for p in stores] == before


def test_prediction_resized_and_missing_gdem_reported(dataset, tmp_path):
    root, pred = dataset
    small = tmp_path / "small"
    small.mkdir()
    for p in pred.glob("flat_*.npy"):
        a = np.load(p)
        np.save(small / p.name, a[::2, ::2])  # half resolution: resized back bilinearly
    cal = tmp_path / "calib.json"
    calmod.calibrate(root, pred, cal, scenes=["flat"])
    s = ev.evaluate(root, small, ["reference-lsq", "tandepth"], tmp_path / "r", calibration=cal,
                    gdem_cache=tmp_path / "cache", error_maps=0)  # fmt: skip
    assert set(s) == {"flat"}  # frames without a prediction are skipped and counted
    assert s["flat"]["reference-lsq"]["abs_rel"] < 0.05
    proto = json.loads((tmp_path / "r" / "protocol.json").read_text())
    assert proto["frames_without_prediction"] == 4
    # A scene whose scene.json names no GDEM: TanDepth falls back, and says so.
    import shutil

    cp = tmp_path / "copy"
    shutil.copytree(root, cp)
    sj = cp / "flat" / "scene.json"
    sj.write_text(json.dumps({**json.loads(sj.read_text()), "sources": {}}))
    s = ev.evaluate(cp, pred, ["tandepth"], tmp_path / "r2", calibration=cal, scenes=["flat"],
                    error_maps=0)  # fmt: skip
    assert s["flat"]["tandepth"]["n_fallback"] == 4
    assert s["flat"]["tandepth"]["fallbacks"] == {"camera-height": 4}
    proto = json.loads((tmp_path / "r2" / "protocol.json").read_text())
    assert "no GDEM" in proto["warnings"][0]
    # A GDEM declared in the scene's datum while it is ellipsoidal: the 45 m gap to the ground
    # below the cameras is detected, reported, and the GDEM is not used.
    sj.write_text(json.dumps({**json.loads(sj.read_text()),
                              "sources": {"gdem": {"path": "../gdem/flat.tif",
                                                   "vertical_datum": "EGM2008"}}}))  # fmt: skip
    s = ev.evaluate(cp, pred, ["tandepth"], tmp_path / "r3", calibration=cal, scenes=["flat"],
                    error_maps=0, gdem_cache=tmp_path / "c3")  # fmt: skip
    assert s["flat"]["tandepth"]["fallbacks"] == {"camera-height": 4}
    w = json.loads((tmp_path / "r3" / "protocol.json").read_text())["warnings"][0]
    assert "vertical datum mismatch" in w and "+45.3" in w


def test_a_single_scene_folder_is_a_dataset(dataset, tmp_path):
    root, pred = dataset
    rec = calmod.calibrate(root / "flat", pred, tmp_path / "c.json")
    assert rec["n_frames"] == 4 and rec["scenes"] == ["flat"]
    s = ev.evaluate(root / "slope", pred, ["reference-lsq"], tmp_path / "r", error_maps=0)
    assert list(s) == ["slope"]


def test_refusals(dataset, tmp_path):
    root, pred = dataset
    with pytest.raises(InputError, match="calibrate"):
        ev.evaluate(root, pred, ["fixed"], tmp_path / "x")
    with pytest.raises(InputError, match="unknown scaling method"):
        ev.evaluate(root, pred, ["magic"], tmp_path / "x")
    with pytest.raises(InputError, match="not found"):
        ev.evaluate(root, tmp_path / "nope", ["reference-lsq"], tmp_path / "x")


def test_synthetic_world_end_to_end(tmp_path):
    """On the synthetic world's ``tiny`` preset: the GDEM is found through scene.json, its
    datum converted with the scene's stated geoid offset and checked against the LiDAR, the
    flight log's altitude sync gives the AGL, and TanDepth scales every frame."""
    synth = pytest.importorskip("uavid3d.synth")
    from uavid3d.camera import camera_center
    from uavid3d.geo.altitude import flight_log_heights
    from uavid3d.geo.flightlog import read_flight_log
    from uavid3d.geo.prepare import prepare_scene
    from uavid3d.store import read_dataset

    out = synth.generate("tiny", tmp_path / "w", seed=3, progress=False)
    gt, pred = out / "gt", out / "predictions" / "da-like"
    cal = tmp_path / "cal.json"
    calmod.calibrate(gt, pred, cal)
    s = ev.evaluate(gt, pred, ["reference-lsq", "fixed", "tandepth"], tmp_path / "r",
                    calibration=cal, gdem_cache=tmp_path / "c", error_maps=0)  # fmt: skip
    proto = json.loads((tmp_path / "r" / "protocol.json").read_text())
    assert proto["warnings"] == []
    for e in s.values():
        assert (
            e["tandepth"]["n_fallback"] == 0
            and e["tandepth"]["n_scaled"] == e["tandepth"]["n_frames"]
        )
        assert e["tandepth"]["abs_rel"] < 2.5 * e["reference-lsq"]["abs_rel"] + 0.01
    _, scenes = read_dataset(gt)
    sc = scenes[0]
    st = prepare_scene(sc, cache_dir=tmp_path / "c")
    chk = st.index["datum_checks"][0]
    assert chk["source"] == "lidar" and chk["ok"] and abs(chk["median_m"]) < 2.0
    assert (
        st.index["vertical"]["offset_m"]
        == -json.loads((out / "world.json").read_text())["geoid_offset_m"]
    )
    # Altitude sync from the take-off record, then AGL of every frame of the sequence.
    seq = sc.frames[0].sequence
    h = flight_log_heights(read_flight_log(out / "flightlog" / f"{seq}.csv"), st.surface)
    frames = [f for f in sc.frames if f.sequence == seq]
    z_true = np.array([camera_center(f.cam_from_world)[2] for f in frames])
    assert np.all(np.abs(h["z"][1:] - z_true) < 6.0)  # GDEM noise, DSM and GPS: metres
    assert np.all(np.abs(h["agl"][1:] - np.array([f.agl_m for f in frames])) < 6.0)


def _results_without_timings(out):
    rows = list(csv.reader((out / "per_frame.csv").open()))
    ms = rows[0].index("ms")
    csv_rows = [[c for i, c in enumerate(r) if i != ms] for r in rows]
    summary = json.loads((out / "summary.json").read_text())
    for by in summary.values():
        for e in by.values():
            e.pop("mean_ms")
    maps = {p.relative_to(out).as_posix(): p.read_bytes() for p in (out / "error_maps").rglob("*.png")}
    return csv_rows, json.dumps(summary, sort_keys=True), maps


def test_workers_give_the_results_of_one_worker(dataset, tmp_path):
    """Frames scored on 2 processes (chunks of frames; a temporal method keeps its scene in one
    chunk) give per_frame.csv, summary.json and error maps equal to one worker's, byte for
    byte, timings aside."""
    root, pred = dataset
    cal = tmp_path / "calib.json"
    calmod.calibrate(root, pred, cal, scenes=["flat"])
    methods = ["reference-lsq", "fixed", "camera-height-fast", "tandepth-fast", "tandepth-robust",
               "tandepth-temporal"]  # fmt: skip
    got = {}
    for w in (1, 2):
        ev.evaluate(root, pred, methods, tmp_path / f"w{w}", calibration=cal, error_maps=2,
                    gdem_cache=tmp_path / "cache", workers=w)  # fmt: skip
        got[w] = _results_without_timings(tmp_path / f"w{w}")
    assert got[1][0] == got[2][0] and got[1][1] == got[2][1]
    assert got[1][2] == got[2][2] and len(got[1][2]) == 2 * 2 * len(methods)


def test_a_frame_queries_the_tiles_once_and_runs_csf_once_per_configuration(dataset, tmp_path,
                                                                            monkeypatch):  # fmt: skip
    """Counting the real work: the three tandepth variants of a frame share one tile query,
    and the methods sharing a CSF configuration one CSF run (tandepth and camera-height: the
    paper's; tandepth-detrend and tandepth-robust: 64x128 + detrend)."""
    from uavid3d.geo.tiles import TileStore
    from uavid3d.scaling import common

    root, pred = dataset
    cal = tmp_path / "calib.json"
    calmod.calibrate(root, pred, cal, scenes=["flat"])
    calls = {"query": 0, "csf": 0}
    query, csf = TileStore.query_view, common.csf_ground_mask

    def counted_query(self, *a, **k):
        calls["query"] += 1
        return query(self, *a, **k)

    def counted_csf(*a, **k):
        calls["csf"] += 1
        return csf(*a, **k)

    monkeypatch.setattr(TileStore, "query_view", counted_query)
    monkeypatch.setattr(common, "csf_ground_mask", counted_csf)
    s = ev.evaluate(root, pred, ["camera-height", "tandepth", "tandepth-detrend", "tandepth-robust"],
                    tmp_path / "r", calibration=cal, gdem_cache=tmp_path / "cache", error_maps=0)  # fmt: skip
    n = sum(e["tandepth"]["n_frames"] for e in s.values())
    assert n == 8 and all(e["tandepth"]["n_fallback"] == 0 for e in s.values())
    assert calls == {"query": n, "csf": 2 * n}
