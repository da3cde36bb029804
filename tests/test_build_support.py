"""Helpers of the builder tests (the fixtures built on them are in ``conftest.py``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TINY_RECIPE = REPO / "recipes" / "synthetic" / "tiny.yaml"


def generate_world(preset: str, out: Path, **kw) -> Path:
    from uavid3d.synth import generate

    return generate(preset, out, seed=kw.pop("seed", 0), progress=False, **kw)


def synthetic_reconstruction(frames: int, points: int, seed: int = 0):
    """pycolmap's synthetic model: one camera (PINHOLE f=300 px, 320x240) seeing ``points``
    points from ``frames`` frames, noise-free observations."""
    import pycolmap

    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_frames_per_rig, o.num_points3D = 1, frames, points
    o.camera_model_id = pycolmap.CameraModelId.PINHOLE
    o.camera_params = [300.0, 300.0, 160.0, 120.0]
    o.camera_width, o.camera_height = 320, 240
    pycolmap.set_random_seed(seed)
    return pycolmap.synthesize_dataset(o)


def manifest(workdir: Path, scene: str = "tiny-a") -> dict:
    return json.loads((Path(workdir) / "dataset" / scene / "MANIFEST.json").read_text())


def run_cli(*args, env_extra: dict | None = None, timeout: float = 180) -> subprocess.CompletedProcess:
    """``python -m uavid3d.cli ARGS`` in a child process (the kill hook SIGKILLs it)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env_extra or {})}
    env.pop("UAVID3D_KILL_AT", None) if not env_extra or "UAVID3D_KILL_AT" not in env_extra else None
    return subprocess.run([sys.executable, "-m", "uavid3d.cli", *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip
