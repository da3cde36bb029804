"""Fixtures shared by the builder tests: a tiny synthetic world generated once per session,
its recipe, and a reference build of scene ``tiny-a`` (helpers that are not fixtures are in
``test_build_support.py``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_build_support import TINY_RECIPE, generate_world, manifest


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """``uavid3d synth tiny`` output (96x192 px, 4 frames per sequence, 3 sequences)."""
    return generate_world("tiny", tmp_path_factory.mktemp("synth") / "tiny")


@pytest.fixture(scope="session")
def small_world(tmp_path_factory):
    """The tiny world rendered larger (192x384, 12 frames per sequence): enough texture for the
    orbit and the forward pass over area a to match, and a forward pass long enough for SfM."""
    return generate_world("tiny", tmp_path_factory.mktemp("synth") / "tiny-192", size=(192, 384), frames=12)


@pytest.fixture(scope="session")
def tiny_recipe(tiny_world):
    from uavid3d.builder.recipe import load_recipe

    return load_recipe(TINY_RECIPE, inputs=tiny_world, scene="tiny-a")


@pytest.fixture(scope="session")
def tiny_reference(tiny_recipe, tmp_path_factory):
    """An uninterrupted local build of tiny-a: (workdir, MANIFEST)."""
    from uavid3d.builder.pipeline import run_build

    wd = tmp_path_factory.mktemp("ref")
    run_build(tiny_recipe, wd)
    return wd, manifest(wd)


# -- submissions: a small fake GT dataset (one scene, 4 frames of 24x48) and predictions for it --
@pytest.fixture(scope="module")
def gt(tmp_path_factory):
    from submission_support import H, W

    from uavid3d.data.fake import make_fake_dataset

    root = tmp_path_factory.mktemp("gt")
    # npy depth so that the HDF5 external-storage attack can point straight at a GT array.
    make_fake_dataset(root, scenes=("alpha",), sequences_per_scene=2, frames_per_sequence=2,
                      size=(H, W), depth_format="npy", sparse_every=0, seed=0)  # fmt: skip
    return root


@pytest.fixture(scope="module")
def frames(gt):
    from uavid3d.store import read_scene

    return [r.frame_id for r in read_scene(gt / "alpha").frames]


@pytest.fixture()
def preds(frames):
    from submission_support import H, W

    rng = np.random.default_rng(0)
    return {f: rng.uniform(0.01, 1.0, (H, W)).astype(np.float32) for f in frames}
