"""Fixtures shared by the builder tests: a tiny synthetic world generated once per session,
its recipe, and a reference build of scene ``tiny-a`` (helpers that are not fixtures are in
``test_build_support.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_build_support import TINY_RECIPE, generate_world, manifest


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """``uavid3d synth tiny`` output (96x192 px, 4 frames per sequence, 3 sequences)."""
    return generate_world("tiny", tmp_path_factory.mktemp("synth") / "tiny")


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
