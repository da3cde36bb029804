"""Shared fixtures of the builder tests (imported by tests/test_build*.py, test_pipeline.py,
test_georeg.py, test_recipe.py): a tiny synthetic world generated once per session, its
recipe, and a reference build of scene ``tiny-a``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TINY_RECIPE = REPO / "recipes" / "synthetic" / "tiny.yaml"


def generate_world(preset: str, out: Path, **kw) -> Path:
    from uavid3d.synth import generate

    return generate(preset, out, seed=kw.pop("seed", 0), progress=False, **kw)


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """``uavid3d synth tiny`` output (96x192 px, 4 frames per sequence, 3 sequences)."""
    return generate_world("tiny", tmp_path_factory.mktemp("synth") / "tiny")


@pytest.fixture(scope="session")
def tiny_recipe(tiny_world):
    from uavid3d.builder.recipe import load_recipe

    return load_recipe(TINY_RECIPE, inputs=tiny_world, scene="tiny-a")


def manifest(workdir: Path, scene: str = "tiny-a") -> dict:
    return json.loads((Path(workdir) / "dataset" / scene / "MANIFEST.json").read_text())


@pytest.fixture(scope="session")
def tiny_reference(tiny_recipe, tmp_path_factory):
    """An uninterrupted local build of tiny-a: (workdir, MANIFEST)."""
    from uavid3d.builder.pipeline import run_build

    wd = tmp_path_factory.mktemp("ref")
    run_build(tiny_recipe, wd)
    return wd, manifest(wd)


def run_cli(*args, env_extra: dict | None = None, timeout: float = 180) -> subprocess.CompletedProcess:
    """``python -m uavid3d.builder.cli ARGS`` in a child process (the kill hook SIGKILLs it)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env_extra or {})}
    env.pop("UAVID3D_KILL_AT", None) if not env_extra or "UAVID3D_KILL_AT" not in env_extra else None
    return subprocess.run([sys.executable, "-m", "uavid3d.builder.cli", *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip
