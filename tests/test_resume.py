"""Exact resume inside the stages: a build SIGKILLed (the whole process group) in the middle of
a step, not only between steps, and restarted publishes the uninterrupted build's scene byte
for byte.

The kills are placed by watching the build's logs (COLMAP's own lines in ``colmap.log``, the
stage lines in ``build.log``): in feature extraction, in the vocabulary-tree matching (the
step's database then holds the sequential matches: resumed in place, the rest of such a step
drew other RANSAC samples and gave another model), in the mapper, in georeferencing, between the plane
sweeps of the dense stage, in its fusion and in publishing. Each restart resumes from what the
previous kill left; the last one runs to the end. (``scripts/resume_check.sh`` does the same on
a flat-urban scene at 20/40/60/80 % of its build time.)
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from test_build_support import TINY_RECIPE, manifest, run_cli

# (log, line that starts the kill, stage it lands in, SfM step it interrupts)
KILLS = [
    ("colmap.log", "Processed file [3/8]", "sfm", "extract"),
    ("colmap.log", "Processing image [1/8]", "sfm", "match"),  # vocab-tree retrieval + matching
    ("colmap.log", "Running rotation averaging", "sfm", "map"),
    ("build.log", "georeg: ICP 2 m", "georeg", None),
    ("colmap.log", "sweep 1/2", "dense", None),
    ("colmap.log", "Fusing image [1/", "dense", None),
    ("build.log", "publish: ", "publish", None),
]


def _new_text(path: Path, offset: int) -> str:
    if not path.exists():
        return ""
    with open(path, "rb") as f:
        f.seek(offset)
        return f.read().decode(errors="replace")


def build_killed_at(args: list, logs: Path, log: str, line: str, timeout: float = 120) -> tuple[bool, float]:
    """Run ``uavid3d ARGS`` in its own process group and SIGKILL the group as soon as ``line``
    appears in ``logs/log`` after the start. (hit, seconds the build ran)."""
    path = logs / log
    offset = path.stat().st_size if path.exists() else 0
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("UAVID3D_KILL_AT", None)
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "uavid3d.cli", *map(str, args)], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    try:
        seen = 0
        while p.poll() is None and time.monotonic() - t0 < timeout:
            size = path.stat().st_size if path.exists() else 0
            if size != seen and line in _new_text(path, offset):
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
                return True, time.monotonic() - t0
            seen = size
            time.sleep(0.0005)
        return False, time.monotonic() - t0
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _database_rows(db: Path) -> dict | None:
    """Rows of the tables the SfM steps fill (None: no database); read-only."""
    if not db.exists():
        return None
    # immutable: no lock or WAL side files, so reading the reference build leaves it untouched
    con = sqlite3.connect(f"file:{db}?mode=ro&immutable=1", uri=True)
    try:
        return {t: con.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
                for t in ("images", "keypoints", "matches", "two_view_geometries")}  # fmt: skip
    finally:
        con.close()


def _before(step: str, final: dict) -> dict | None:
    """What database.db holds while ``step`` runs (``final``: the finished build's rows)."""
    if step == "extract":
        return None
    if step == "match":
        return {**final, "matches": 0, "two_view_geometries": 0}
    return final


def _published_files(scene_dir: Path) -> dict[str, bytes]:
    """Every file of a published scene, hidden ones included (a leftover temp file counts)."""
    return {p.relative_to(scene_dir).as_posix(): p.read_bytes() for p in sorted(scene_dir.rglob("*")) if p.is_file()}


def test_builds_killed_inside_steps_resume_to_the_same_scene(tiny_world, tiny_reference, tmp_path):
    wd = tmp_path / "w"
    root = wd / "build" / "tiny-a"
    base = ["build", TINY_RECIPE, "--inputs", tiny_world, "--workdir", wd, "--scene", "tiny-a"]
    mid_step = []
    final_rows = _database_rows(tiny_reference[0] / "build" / "tiny-a" / "sfm" / "database.db")
    for log, line, stage, step in KILLS:
        hit, _ = build_killed_at(base, root / "logs", log, line)
        assert hit, f"the build finished before {line!r} appeared in {log}: the kill point moved"
        # Killed inside the stage: no record yet, its partial folder kept for the resume.
        assert not (root / "records" / f"{stage}.json").exists(), (line, stage)
        assert not (wd / "dataset" / "tiny-a").exists(), "a killed build published a scene"
        if step is not None:
            sfm = root / ".partial" / "sfm"
            mid = not (sfm / f".done-{step}").exists()
            mid_step.append(mid)
            if mid:  # a step killed midway left the stage's database as the step before made it
                assert _database_rows(sfm / "database.db") == _before(step, final_rows), step
    # The kill lands within a millisecond or so of its line: at least the one in extraction
    # (~60 ms of work left after image 3 of 8) interrupts its step.
    assert any(mid_step), "no kill landed inside an SfM step"
    r = run_cli(*base)
    assert r.returncode == 0, r.stderr[-2000:]
    ref_wd, ref_manifest = tiny_reference
    got = manifest(wd)
    bad = sorted(k for k in set(got["files"]) | set(ref_manifest["files"])
                 if got["files"].get(k) != ref_manifest["files"].get(k))  # fmt: skip
    assert bad == [], f"resumed build differs in {len(bad)} files: {bad[:8]}"
    assert got == ref_manifest
    ref_files = _published_files(ref_wd / "dataset" / "tiny-a")
    files = _published_files(wd / "dataset" / "tiny-a")
    assert sorted(files) == sorted(ref_files)
    assert all(files[k] == ref_files[k] for k in files)
    # Nothing of the killed attempts is left in the stage folders.
    assert not list(root.glob("*/.attempt-*")) and not list(root.glob(".partial/*"))
    rec = json.loads((root / "records" / "sfm.json").read_text())
    assert rec["outputs"] == json.loads((ref_wd / "build" / "tiny-a" / "records" / "sfm.json").read_text())["outputs"]
