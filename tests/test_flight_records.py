"""Flight records as drones write them (issue 15): DJI's per-frame ``.SRT`` video telemetry read
as a flight log, synchronised to the sampled frames by ``FrameCnt``, its altitude datum stated
in the recipe; the synthetic world writes it (``synth --srt``) without changing anything else.

Truth: the synthetic world's GT camera poses, and the CSV flight log of the same flight."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest
from test_build_support import TINY_RECIPE, generate_world

from uavid3d.builder.recipe import RecipeError, load_recipe, parse_recipes
from uavid3d.errors import InputError
from uavid3d.geo.flightlog import read_dji_srt, read_flight_log


@pytest.fixture(scope="module")
def srt_world(tmp_path_factory):
    return generate_world("tiny", tmp_path_factory.mktemp("srt") / "tiny", srt=True)


def _digest(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.suffix != ".SRT"}  # fmt: skip


def test_synth_srt_is_the_csv_flight_at_dji_precision(srt_world, tiny_world):
    assert _digest(srt_world) == _digest(tiny_world)  # --srt only adds the .SRT files
    for seq in ("seq1", "seq2", "seq3"):
        srt = read_flight_log(srt_world / "flightlog" / f"{seq}.SRT", complete=True)
        csv = read_flight_log(srt_world / "flightlog" / f"{seq}.csv")
        air = csv["image"] != ""  # the video starts in the air: no take-off record
        assert np.array_equal(srt["frame"], [int(n[:6]) for n in csv["image"][air]])
        assert np.allclose(srt["time"], csv["time"][air])
        for k in ("lat", "lon"):
            assert np.abs(srt[k] - csv[k][air]).max() <= 5e-7  # 6 decimals of a degree
        assert np.abs(srt["alt"] - csv["alt"][air]).max() < 1e-9
        assert np.abs(srt["rel_alt"] - csv["rel_alt"][air]).max() < 1e-9


def test_older_dji_srt_spellings():
    import tempfile
    from pathlib import Path

    text = ("1\n00:00:00,000 --> 00:00:01,000\nHOME(7.0100,52.2000) 2019.05.01 10:00:00\n"
            "GPS(7.024001,52.210296,127.75M) BAROMETER:45.0M ISO:100\n\n"
            "2\n00:00:01,000 --> 00:00:02,000\nHOME(7.0100,52.2000) 2019.05.01 10:00:01\n"
            "GPS(7.024101,52.210396,128.00M) BAROMETER:45.2M ISO:100\n\n"
            "3\r\n00:00:02,000 --> 00:00:02,033\r\n<font size=\"36\">FrameCnt : 61, DiffTime : 33ms\r\n"
            "[latitude : 52.2104] [longtitude : 7.0242] [altitude: 128.50] </font>\r\n")  # fmt: skip
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "DJI_0001.SRT"
        p.write_text(text)
        log = read_dji_srt(p, complete=True)
        assert np.allclose(log["lon"], [7.024001, 7.024101, 7.0242])
        assert np.allclose(log["lat"], [52.210296, 52.210396, 52.2104])
        assert np.allclose(log["alt"], [127.75, 128.0, 128.5])
        assert np.allclose(log["rel_alt"][:2], [45.0, 45.2]) and np.isnan(log["rel_alt"][2])
        assert np.allclose(log["time"], [0.0, 1.0, 2.0])
        assert log["frame"][2] == 60 and np.isnan(log["frame"][0])  # GPS(...) records: by time
        p.write_text("1\n00:00:00,000 --> 00:00:00,033\n[latitude: 52.2] [rel_alt: 3.0]\n")
        with pytest.raises(InputError, match="DJI_0001.SRT: subtitle 1 has no longitude"):
            read_dji_srt(p)


def _recipe(world, flightlog: dict):
    import yaml

    data = yaml.safe_load(TINY_RECIPE.read_text())
    data["georef"].pop("gcp")  # the flight record alone starts the alignment
    data["georef"]["flightlog"] = flightlog
    return [r for r in parse_recipes(data, path=TINY_RECIPE, inputs=world) if r.scene == "tiny-a"][0]


def test_srt_altitude_datum_must_be_stated(srt_world):
    with pytest.raises(RecipeError, match="'georef.flightlog.vertical_datum' must be stated for a DJI .SRT"):
        _recipe(srt_world, {"files": "flightlog/{sequence}.SRT", "height_offset_m": -45.3})


@pytest.fixture(scope="module")
def srt_flight(tmp_path_factory):
    """A longer flight (10 frames per sequence): 4 frames of an orbit leave too few SfM points."""
    return generate_world("tiny", tmp_path_factory.mktemp("srt10") / "tiny", srt=True, frames=10)


def test_srt_georeferences_the_build_as_well_as_the_csv(srt_flight, tmp_path):
    from uavid3d.builder.pipeline import run_build

    stated = {"crs": "EPSG:4326", "vertical_datum": "ellipsoidal", "height_offset_m": -45.3}
    csv = _recipe(srt_flight, {"files": "flightlog/{sequence}.csv", **stated})
    srt = _recipe(srt_flight, {"files": "flightlog/{sequence}.SRT", **stated})
    run_build(csv, tmp_path / "csv", until="georeg", accept_qa=True)  # parity, not the gate
    run_build(srt, tmp_path / "srt", until="georeg", accept_qa=True)
    g_csv = _georeg(tmp_path / "csv")
    g_srt = _georeg(tmp_path / "srt")
    i_csv, i_srt = g_csv["init"], g_srt["init"]
    assert i_srt["method"] == i_csv["method"] == "flightlog"
    assert i_srt["frames"] == i_csv["frames"] >= 8  # every registered frame synchronised by FrameCnt
    # The initial similarity from the SRT puts the reconstruction as close to the LiDAR as the
    # CSV's does (the 6-decimal positions move it by centimetres, not metres).
    d_csv, d_srt = i_csv["median_distance_to_lidar_m"], i_srt["median_distance_to_lidar_m"]
    assert abs(d_srt - d_csv) < 0.5 and d_srt < 5.0
    assert abs(i_srt["scale"] / i_csv["scale"] - 1) < 0.02
    assert abs(i_srt["median_dz_to_lidar_m"] - i_csv["median_dz_to_lidar_m"]) < 0.3
    # The final camera centres. Without GCPs the horizontal position rests on the GPS (0.8 m
    # noise plus a random walk) and on a LiDAR fit of ~100 SfM points over flat ground, which
    # the flight-log positions hold at 3 m (refine_sigma_flightlog_m): the two builds, whose
    # inputs differ only by the SRT's rounding, settle up to ~2 m apart, both within ~2 m of the
    # truth (medians 1.90 / 1.67 m, 2.10 m apart at most, since SfM takes its retrieval pairs
    # from the one-thread generator of the exact matcher; 1.64 / 1.87 m and ~1 m apart before;
    # 3.6 / 3.9 m with a point-to-point ICP after the GPS start, 13.5 / 7.8 m before the
    # anchored refinement, whose LiDAR-only version stepped along directions flat ground does
    # not measure).
    gt = _gt_centres(srt_flight / "gt" / "tiny-a")
    c_csv, c_srt = _centres(tmp_path / "csv"), _centres(tmp_path / "srt")
    assert sorted(c_csv) == sorted(c_srt) and len(c_csv) >= 8
    between = [np.linalg.norm(c_srt[k] - c_csv[k]) for k in c_csv]
    e_csv = np.median([np.linalg.norm(c_csv[k] - gt[k]) for k in c_csv])
    e_srt = np.median([np.linalg.norm(c_srt[k] - gt[k]) for k in c_srt])
    print(f"camera centres vs truth: median {e_csv:.2f} m (CSV), {e_srt:.2f} m (SRT); "
          f"SRT vs CSV: max {max(between):.2f} m")
    assert max(between) < 2.5  # GPS-only georeferencing: metres of noise, not a parity of bits
    assert e_csv < 3.0 and e_srt < 3.0  # 1.90 / 1.67 m measured (no ICP after a GPS start)
    for g in (g_csv, g_srt):
        assert "rejected" not in g["icp"]["levels"][-1]  # the refinement improved its cost
        # Metres, as the cameras: 2.51 m on 2026-12-24's machine (another CPU, another SfM model;
        # the cameras 1.94 / 1.67 m off), under 2.5 m on 2026-12-22's.
        assert g["residuals"]["sfm_to_lidar_stable"]["median_m"] < 3.0


def _centres(wd, scene="tiny-a") -> dict:
    """World camera centres (CRS coordinates) of a build's georeg model, by frame id."""
    import pycolmap

    g = _georeg(wd, scene)
    rec = pycolmap.Reconstruction(str(wd / "build" / scene / "georeg" / "model"))
    shift = np.asarray(g["global_shift"])
    return {Path(im.name).stem: im.projection_center() + shift for im in rec.images.values() if im.has_pose}


def _gt_centres(gt) -> dict:
    import csv
    import json

    from scipy.spatial.transform import Rotation

    shift = np.asarray(json.loads((gt / "scene.json").read_text())["global_shift"])
    out = {}
    with open(gt / "frames.csv", newline="") as f:
        for r in csv.DictReader(f):
            R = Rotation.from_quat([float(r[k]) for k in ("qx", "qy", "qz", "qw")]).as_matrix()
            out[r["frame_id"]] = -R.T @ np.array([float(r[k]) for k in ("tx", "ty", "tz")]) + shift
    return out


def _georeg(wd, scene="tiny-a"):
    import json

    return json.loads((wd / "build" / scene / "georeg" / "georeg.json").read_text())


def test_load_recipe_reads_the_shipped_tiny_recipe_unchanged():
    r = load_recipe(TINY_RECIPE, scene="tiny-a")
    assert dataclasses.asdict(r.georef.flightlog)["vertical_datum"] == "ellipsoidal"


def test_flight_log_start_of_a_near_straight_8_frame_flight(tmp_path):
    """Issue 15: 8 frames of the tiny world, flight log only, stopped with "the reconstruction sits
    +83.7 m above the LiDAR": 8 positions along 20 m, wiggling sideways by about the GPS noise,
    gave a Sim3 that turned the model upside down (cameras looking up). The start now comes from
    the line and the ground plane, oriented by the viewing directions."""
    import pycolmap

    from uavid3d.builder.pipeline import run_build

    world = generate_world("tiny", tmp_path / "tiny", frames=8)
    recipe = _recipe(world, {"files": "flightlog/{sequence}.csv", "crs": "EPSG:4326",
                             "vertical_datum": "ellipsoidal", "height_offset_m": -45.3})  # fmt: skip
    run_build(recipe, tmp_path / "wd", until="georeg", accept_qa=True)  # the start, not the gate
    init = _georeg(tmp_path / "wd")["init"]
    assert init["method"] == "flightlog" and init["frames"] >= 8 and init["degenerate_line"]
    assert abs(init["median_dz_to_lidar_m"]) < 5.0
    rec = pycolmap.Reconstruction(str(tmp_path / "wd" / "build" / "tiny-a" / "georeg" / "model"))
    looks = [im.cam_from_world().rotation.matrix()[2][2] for im in rec.images.values() if im.has_pose]
    assert max(looks) < -0.3  # every camera looks down (the synthetic camera: ~55 deg below the horizon)
    gt, c = _gt_centres(world / "gt" / "tiny-a"), _centres(tmp_path / "wd")
    assert np.median([np.linalg.norm(c[k] - gt[k]) for k in c]) < 6.0
