"""Flight-log pose priors in SfM: the mapper's camera positions are held by the flight log
(incremental: ``use_prior_position``; global: the pose-prior bundle adjuster afterwards), so
the model comes out in the priors' metric frame."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pycolmap
import pytest
from test_build_support import synthetic_reconstruction

from uavid3d.builder.sfm_priors import prior_bundle_adjustment


def _synthetic(seed: int = 0):
    return synthetic_reconstruction(8, 500, seed)


def _centres(rec) -> dict:
    return {rec.images[i].name: rec.images[i].projection_center() for i in sorted(rec.reg_image_ids())}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_prior_adjustment_moves_a_model_into_the_priors_frame(seed):
    """A model in an arbitrary similarity frame, priors = the true centres x 20 (metres) with
    0.3 m of noise: afterwards every centre is within 0.4 m of the truth, the shape untouched
    (noise-free observations stay within 0.02 px)."""
    rec = _synthetic(seed)
    truth = {n: 20.0 * c for n, c in _centres(rec).items()}
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    rec.transform(pycolmap.Sim3d(0.37, pycolmap.Rotation3d(q), rng.normal(0, 50, 3)))
    before = max(np.linalg.norm(c - truth[n]) for n, c in _centres(rec).items())
    assert before > 10.0
    priors = {n: c + rng.normal(0, 0.3, 3) for n, c in truth.items()}
    rep = prior_bundle_adjustment(rec, priors, [1.0, 1.0, 1.0], ransac_m=2.0)
    assert rep["adjusted"] and rep["prior_residual_median_m"] < 0.6
    err = [np.linalg.norm(c - truth[n]) for n, c in _centres(rec).items()]
    assert max(err) < 0.4, err
    assert rec.compute_mean_reprojection_error() < 0.02  # px: the priors pull the shape only a little


def test_prior_adjustment_needs_three_priors():
    rec = _synthetic()
    names = [rec.images[i].name for i in sorted(rec.reg_image_ids())][:2]
    rep = prior_bundle_adjustment(rec, {n: np.zeros(3) for n in names}, [3.0, 3.0, 10.0], 6.0)
    assert rep == {"adjusted": False, "why": "2 registered frames have a prior (3 needed)"}


def _truth_centres(world, scene) -> dict:
    from uavid3d.camera import camera_center
    from uavid3d.store import read_scene

    gt = read_scene(world / "gt" / scene)
    return {f.frame_id: camera_center(f.cam_from_world) + np.asarray(gt.meta.global_shift) for f in gt.frames}


@pytest.mark.parametrize("mapper", ["global", "incremental"])
def test_sfm_with_flightlog_priors_is_metric_and_near_the_flown_track(small_world, tmp_path, mapper):
    """Built to ``sfm`` on the small tiny world: the model is in the priors' frame, so without
    any georeferencing its camera spacing is metric (within 6 % of the truth's: the GPS noise over a 35 m pass) and its camera
    centres lie within a few GPS sigmas of the truth (shifted by the priors' origin)."""
    from test_build_support import TINY_RECIPE

    from uavid3d.builder.frames import read_frames_json
    from uavid3d.builder.pipeline import run_build
    from uavid3d.builder.recipe import load_recipe
    from uavid3d.builder.sfm import resolve_conf
    from uavid3d.builder.sfm_priors import pose_priors

    r = load_recipe(TINY_RECIPE, inputs=small_world, scene="tiny-a")
    r.frames.size = [192, 384]
    r.sfm = dataclasses.replace(r.sfm, mapper=mapper)
    run_build(r, tmp_path, until="sfm")
    root = tmp_path / "build" / "tiny-a"
    sfm = json.loads((root / "sfm" / "sfm.json").read_text())
    # The incremental mapper keeps the orbit and the forward pass in two models of 12 frames
    # here, with or without priors (the tiny recipe is set up for the global one).
    assert sfm["pose_priors"]["frames"] == 24 and sfm["registered"] >= (20 if mapper == "global" else 12)
    info = read_frames_json(root / "frames")
    priors = pose_priors(r, info, resolve_conf(r.sfm.preset, dataclasses.asdict(r.sfm)))
    fid = {n.split("/", 1)[-1]: f["frame_id"] for f in info["frames"] for n in [str(f["image"])[len("images/"):]]}
    rec = pycolmap.Reconstruction(str(root / "sfm" / "model"))
    truth = _truth_centres(small_world, "tiny-a")
    names = [rec.images[i].name for i in sorted(rec.reg_image_ids())]
    C = np.array([rec.images[i].projection_center() for i in sorted(rec.reg_image_ids())])
    T = np.array([truth[fid[n.split("/", 1)[-1]]] for n in names])
    P = np.array([priors[n] for n in names])
    origin = np.median(T - P, axis=0)  # the priors' frame = CRS minus a rounded centre
    d_model = np.linalg.norm(C[:, None] - C[None], axis=-1)
    d_true = np.linalg.norm(T[:, None] - T[None], axis=-1)
    far = d_true > 10.0
    assert abs(np.median(d_model[far] / d_true[far]) - 1.0) < 0.06  # GPS noise over a 35 m pass
    err = np.linalg.norm(C + origin - T, axis=1)
    assert np.median(err) < 3.0 and err.max() < 8.0, err
    # The stage's database keeps no priors: they live in the map step's own copy.
    db = pycolmap.Database.open(str(root / "sfm" / "database.db"))
    try:
        assert db.num_pose_priors() == 0
    finally:
        db.close()


def test_pose_priors_modes(tiny_recipe, tiny_world):
    from uavid3d.builder.sfm import resolve_conf
    from uavid3d.builder.sfm_priors import uses_priors
    from uavid3d.errors import InputError

    conf = resolve_conf("fast")
    assert conf["pose_priors"] == "auto" and uses_priors(tiny_recipe, conf)
    assert not uses_priors(tiny_recipe, conf | {"pose_priors": "none"})
    no_log = dataclasses.replace(tiny_recipe, georef=dataclasses.replace(tiny_recipe.georef, flightlog=None))
    assert not uses_priors(no_log, conf)
    with pytest.raises(InputError, match="no georef.flightlog"):
        uses_priors(no_log, conf | {"pose_priors": "flightlog"})


@pytest.mark.parametrize("mode", ["auto", "none"])
def test_a_changed_flight_log_rebuilds_sfm_only_when_it_holds_the_mapping(tiny_world, tmp_path, mode):
    """The flight log is an input of the sfm stage exactly when its positions are priors: one
    GPS row edited, SfM is rebuilt with priors and stays cached without them."""
    import shutil

    from test_build_support import TINY_RECIPE

    from uavid3d.builder.pipeline import run_build
    from uavid3d.builder.recipe import load_recipe

    world = tmp_path / "world"
    shutil.copytree(tiny_world, world)
    r = load_recipe(TINY_RECIPE, inputs=world, scene="tiny-a")
    r.sfm = dataclasses.replace(r.sfm, pose_priors=mode)
    wd = tmp_path / "w"
    assert run_build(r, wd, until="sfm").stages["sfm"]["status"] == "built"
    log = world / "flightlog" / "seq1.csv"
    lines = log.read_text().splitlines()
    head = lines[0].split(",")
    row = lines[2].split(",")
    row[head.index("lat")] = f"{float(row[head.index('lat')]) + 1e-5:.8f}"  # ~1 m north
    log.write_text("\n".join([*lines[:2], ",".join(row), *lines[3:]]) + "\n")
    again = run_build(r, wd, until="sfm").stages["sfm"]["status"]
    assert again == ("built" if mode == "auto" else "cached")
