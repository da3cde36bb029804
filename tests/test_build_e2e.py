"""End to end on synthetic worlds: ``recipes propose`` groups the sequences by place, and a
small world built from its raw inputs lands near its ground truth.

The full-size figures (flat-urban, hilly-mixed at 512x1024) take minutes per scene on two
cores; they are measured with ``uavid3d build`` + ``uavid3d check build`` (see the
builder's notes), not here."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml
from test_build_support import TINY_RECIPE

from uavid3d.builder.inputs import check_inputs
from uavid3d.builder.pipeline import run_build
from uavid3d.builder.proposal import find_sequences, propose
from uavid3d.builder.recipe import load_recipe, load_recipes
from uavid3d.perf.compare import compare_to_gt


def test_propose_keeps_places_apart_on_textures(tmp_path):
    """Three 'sequences' cut from two unrelated textures: the two from the same texture are
    one scene, the third its own."""
    rng = np.random.default_rng(0)
    tex = [cv2.GaussianBlur(rng.integers(0, 255, (300, 450, 3), dtype=np.uint8), (3, 3), 0) for _ in range(2)]
    # A UAVid-like root: train/ valid/ test/ folders of SEQ/Images.
    for name, split, t, dx in (("alpha", "train", 0, 0), ("beta", "valid", 0, 60), ("gamma", "test", 1, 0)):
        d = tmp_path / "seqs" / split / name / "Images"
        d.mkdir(parents=True)
        for i in range(3):
            cv2.imwrite(str(d / f"{i:06d}.png"), tex[t][30 * i:30 * i + 180, dx + 40 * i:dx + 40 * i + 240])
    res = propose(tmp_path / "seqs", tmp_path / "out", keyframes=3, prefix="s")
    assert sorted(res.scenes.values()) == [["alpha", "beta"], ["gamma"]]
    assert res.links.get("alpha|beta", 0) >= 20 and res.links.get("alpha|gamma", 0) < 20
    text = (tmp_path / "out" / "s01.yaml").read_text()
    assert text.startswith("# Proposed by") and "Fill in 'location'" in text
    d = yaml.safe_load(text)
    assert d["sequences"] == [{"name": "alpha", "images": "seqs/train/alpha/Images"},
                              {"name": "beta", "images": "seqs/valid/beta/Images"}]  # fmt: skip


@pytest.mark.slow
def test_propose_groups_the_synthetic_sequences(small_world, tmp_path):
    seqs = find_sequences(small_world / "sequences")
    assert sorted(seqs) == ["seq1", "seq2", "seq3"]
    res = propose(small_world / "sequences", tmp_path / "recipes", template=TINY_RECIPE, keyframes=5, prefix="tiny-")
    assert sorted(res.scenes.values()) == [["seq1", "seq2"], ["seq3"]]  # area a together, area b apart
    for p in res.recipes:
        r = load_recipe(p)  # the proposed recipes are valid and point at the inputs
        assert r.location.crs == "EPSG:25832" and r.georef.lidar is not None
        assert check_inputs(r) == []
    d = yaml.safe_load(res.recipes[0].read_text())
    assert d["sequences"] == [{"name": "seq1", "images": "sequences/seq1/Images"},
                              {"name": "seq2", "images": "sequences/seq2/Images"}]  # fmt: skip


@pytest.mark.slow
def test_small_world_built_from_raw_inputs_is_near_its_ground_truth(small_world, tmp_path):
    """192x384 frames and a sparse LiDAR (1.5 pts/m2) are far from the real set-up, so the
    bounds are loose; the point is the whole chain (frames -> SfM -> GCP + LiDAR -> sparse
    depth -> store) in the right frame, scale and units, reading nothing from gt/."""
    recipe = next(r for r in load_recipes(TINY_RECIPE, inputs=small_world) if r.scene == "tiny-b")
    recipe.frames.size = [192, 384]
    res = run_build(recipe, tmp_path / "w")
    assert res.manifest.exists()
    c = compare_to_gt(res.manifest.parent, small_world / "gt" / "tiny-b")
    assert c["registered_fraction"] == 1.0
    assert c["centre_error_m"]["median"] < 3.0 and c["scale"]["scale_error"] < 0.03, c
    assert c["rotation_error_deg"]["median"] < 3.0 and c["depth"]["pixel_median_abs_rel"] < 0.06, c


@pytest.mark.slow
def test_small_world_dense_labels_match_ground_truth(small_world, tmp_path):
    """The dense stage through the builder on SfM poses aligned to the LiDAR: dense frames get
    MVS labels close to the exact depth and far denser than the sparse ones; the QA report
    holds the roof check. (Full size, flat-urban / hilly-mixed: AbsRel ~0.005, coverage ~85 %,
    measured with ``uavid3d check build``; here 192x384 frames, so looser.)"""
    recipe = next(r for r in load_recipes(TINY_RECIPE, inputs=small_world) if r.scene == "tiny-a")
    recipe.frames.size = [192, 384]
    res = run_build(recipe, tmp_path / "w")
    c = compare_to_gt(res.manifest.parent, small_world / "gt" / "tiny-a")
    from uavid3d.store import read_scene

    scene = read_scene(res.manifest.parent)
    d = c["dense"]
    assert d["frames"] == sum(f.kind == "dense" for f in scene.frames) >= 4, c
    assert d["abs_rel"] < 0.03 and d["coverage"] > 0.4, c
    cov = {k: np.mean([(scene.load_depth(f.frame_id) > 0).mean() for f in scene.frames if f.kind == k])
           for k in ("dense", "sparse")}  # fmt: skip
    assert cov["dense"] > 10 * cov["sparse"], cov
    qa = json.loads((res.manifest.parent / "qa" / "report.json").read_text())
    roof = qa["dense"]["lidar_roof_check"]["point_to_surface"]
    assert roof["n"] > 100 and roof["median"] < 0.6, roof


@pytest.mark.slow
def test_self_calibrating_build_publishes_undistorted_pinhole(small_world, tmp_path):
    """Without a ``camera:`` section (UAVid publishes no calibration) SfM estimates a
    SIMPLE_RADIAL camera and the sfm stage undistorts: the scene is PINHOLE at the output size."""
    import pycolmap

    from uavid3d.store import read_scene

    recipe = next(r for r in load_recipes(TINY_RECIPE, inputs=small_world) if r.scene == "tiny-b")
    recipe.camera = None
    recipe.frames.size = [192, 384]
    # About the camera model only: a self-calibrated 12-frame pass may miss the geometry gate.
    res = run_build(recipe, tmp_path / "w", accept_qa=True)
    sfm = res.stages["sfm"]["summary"]
    assert sfm["registered"] == 12
    scene = read_scene(res.manifest.parent, check=True)
    rec = pycolmap.Reconstruction(str(res.manifest.parent / "colmap"))
    cams = list(rec.cameras.values())
    assert [c.model.name for c in cams] == ["PINHOLE"] and (cams[0].width, cams[0].height) == (384, 192)
    assert scene.frames[0].camera.shape == (192, 384)
    assert abs(scene.frames[0].camera.fx / 264.27 - 1) < 0.2  # self-calibrated focal length
