"""The stage runner: ``frames -> sfm -> georeg -> sparse -> dense -> publish`` for one recipe.

Layout of a work folder::

    WORKDIR/.lock                          held (flock) by the one builder using WORKDIR
    WORKDIR/build/<scene>/<stage>/         a finished stage's outputs
    WORKDIR/build/<scene>/.partial/<stage> a stage being built (kept for resuming)
    WORKDIR/build/<scene>/records/<stage>.json
    WORKDIR/build/<scene>/logs/            build.log, colmap.log
    WORKDIR/dataset/<scene>/               the published scene (canonical layout)
    WORKDIR/dataset/dataset.json

**Records.** A stage is done when its record exists and is valid: the record holds a key
(sha256 over the stage's parameters, the source of its code, the versions of the tools whose
output it writes, the raw input files' size and mtime, and the output digests of the stages
it reads) and the sha256 of every output file. On the next run a stage is skipped when its key
is unchanged and every output still has its checksum; anything else (an edited recipe, a new
pycolmap, a corrupt or missing file) rebuilds it. The record is written **last**, after the
outputs were moved into place, so a kill at any point leaves either a valid record or none.

**Resume.** A stage writes into ``.partial/<stage>`` (tagged with its key); per-frame tasks
write each file atomically and skip files that exist, and SfM skips its finished steps, so a
killed build resumes where it stopped. The partial folder becomes the stage folder with one
rename; the published scene is renamed from ``dataset/.partial/<scene>`` the same way, so ``dataset/`` never
holds a partial scene.

**Kill hook** (tests): ``UAVID3D_KILL_AT=<stage>:<n>`` sends SIGKILL to the builder at the n-th
checkpoint of that stage (1-based: each finished task or step), ``<stage>:start`` before it
runs, ``<stage>:commit`` when its outputs are complete but not yet moved, ``<stage>:record``
after the move and before the record.

New stages register with :func:`register_stage`, as the dense MVS stage does:
``register_stage(Stage("dense", ("frames", "sfm", "georeg"), ...), after="sparse")``; the
publish stage reads it as an optional dependency and takes ``dense/depth/<frame_id>.npy`` (or
``dense/depth/<sequence>/<frame_id>.npy``) for the frames the recipe marks dense.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import importlib.util
import json
import os
import shutil
import signal
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .. import __version__
from ..errors import InputError
from ..store import atomic_write_json, sha256_file, write_dataset_index
from .common import tool_versions
from .recipe import Recipe, require_inputs

__all__ = ["Stage", "STAGES", "register_stage", "Build", "run_build", "workdir_lock",
           "stage_names", "KillHook", "BuildResult"]  # fmt: skip

RECORD_VERSION = 1


@dataclass
class Stage:
    """One stage. ``run(build, out) -> summary`` writes into ``out``; ``params(recipe)`` is
    what the stage's output depends on; ``raw_inputs(recipe)`` the input files it reads."""

    name: str
    deps: tuple[str, ...]
    code: tuple[str, ...]
    params: Callable[[Recipe], dict]
    run: Callable[[Build, Path], dict]
    raw_inputs: Callable[[Recipe], list[Path]] = lambda r: []
    final_dir: Callable[[Build], Path] | None = None
    post_commit: Callable[[Build], None] | None = None
    # Outputs whose content is deterministic but whose bytes are not (SQLite pages written by
    # several threads): recorded as present, not hashed, so they do not make later stages
    # look stale.
    volatile: tuple[str, ...] = ()
    # Stages read when registered (publish reads dense labels once a dense stage exists).
    optional_deps: tuple[str, ...] = ()

    def inputs(self) -> tuple[str, ...]:
        return self.deps + tuple(d for d in self.optional_deps if d in STAGES)


STAGES: dict[str, Stage] = {}


def register_stage(stage: Stage, *, after: str | None = None) -> None:
    """Add (or replace) a stage; ``after`` places it behind an existing one."""
    items = [(k, v) for k, v in STAGES.items() if k != stage.name]
    if after is None:
        items.append((stage.name, stage))
    else:
        pos = [k for k, _ in items].index(after) + 1
        items.insert(pos, (stage.name, stage))
    STAGES.clear()
    STAGES.update(items)


def stage_names() -> list[str]:
    return list(STAGES)


# -- kill hook -------------------------------------------------------------------------------
class KillHook:
    """Deterministic crash points for tests (see the module docstring)."""

    def __init__(self, spec: str | None = None):
        spec = os.environ.get("UAVID3D_KILL_AT", "") if spec is None else spec
        self.stage, _, self.point = spec.partition(":") if spec else ("", "", "")
        self.count = 0

    def _die(self, where):
        print(f"UAVID3D_KILL_AT: killing the build at {where}", file=sys.stderr, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)

    def tick(self, stage: str) -> None:
        if stage == self.stage and self.point.isdigit():
            self.count += 1
            if self.count == int(self.point):
                self._die(f"{stage}:{self.count}")

    def at(self, stage: str, point: str) -> None:
        if stage == self.stage and point == self.point:
            self._die(f"{stage}:{point}")


# -- lock ------------------------------------------------------------------------------------
@contextlib.contextmanager
def workdir_lock(workdir: Path):
    """Exclusive use of a work folder (``flock``: released by the kernel even on kill -9)."""
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / ".lock"
    f = open(path, "a+")  # noqa: SIM115 (held for the duration)
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        who = f.read().strip() or "another process"
        f.close()
        raise InputError(f"{path}: the work folder is in use by another build ({who}); "
                         "one builder per work folder") from None  # fmt: skip
    try:
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        yield
    finally:
        with contextlib.suppress(OSError):
            f.truncate(0)
        f.close()  # closing releases the flock


# -- hashing ---------------------------------------------------------------------------------
def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


_CODE_CACHE: dict[str, str] = {}


def _code_hash(modules: tuple[str, ...]) -> str:
    h = hashlib.sha256(__version__.encode())
    for m in sorted(modules):
        if m not in _CODE_CACHE:
            spec = importlib.util.find_spec(m)
            _CODE_CACHE[m] = hashlib.sha256(Path(spec.origin).read_bytes()).hexdigest()
        h.update(f"{m}:{_CODE_CACHE[m]}".encode())
    return h.hexdigest()


def _fingerprint(paths: list[Path], base: Path | None) -> list:
    out = []
    for p in sorted(set(paths)):
        try:
            st = p.stat()
            rel = str(p.relative_to(base)) if base and p.is_relative_to(base) else str(p)
            out.append([rel, st.st_size, st.st_mtime_ns])
        except FileNotFoundError:
            out.append([str(p), None, None])
    return out


def _output_files(d: Path, volatile: tuple[str, ...] = ()) -> dict[str, str]:
    """sha256 of every file under ``d``; hidden names (temp files, step markers) excluded,
    ``volatile`` ones only marked present."""
    out = {}
    if not d.is_dir():
        return out
    for p in sorted(d.rglob("*")):
        rel = p.relative_to(d)
        if any(part.startswith(".") for part in rel.parts) or not p.is_file():
            continue
        out[rel.as_posix()] = "present" if rel.as_posix() in volatile else sha256_file(p)
    return out


def _rmtree(p: Path) -> None:
    if p.exists():
        shutil.rmtree(p)


# -- the build -------------------------------------------------------------------------------
@dataclass
class BuildResult:
    scene: str
    dataset: Path
    stages: dict[str, dict] = field(default_factory=dict)

    @property
    def manifest(self) -> Path:
        return self.dataset / self.scene / "MANIFEST.json"


class Build:
    """What a stage's ``run`` sees: the recipe, the folders, the executor, the hooks."""

    def __init__(self, recipe: Recipe, workdir: Path, executor, kill: KillHook):
        self.recipe = recipe
        self.workdir = Path(workdir).resolve()
        self.root = self.workdir / "build" / recipe.scene
        self.dataset = self.workdir / "dataset"
        self.records = self.root / "records"
        self.logs = self.root / "logs"
        self.executor = executor
        self.kill = kill
        self._stage = ""

    def dir(self, stage: str) -> Path:
        s = STAGES[stage]
        return s.final_dir(self) if s.final_dir else self.root / stage

    def checkpoint(self) -> None:
        self.kill.tick(self._stage)

    def log(self, msg: str) -> None:
        line = f"[{self.recipe.scene}] {self._stage}: {msg}" if self._stage else f"[{self.recipe.scene}] {msg}"
        print(line, file=sys.stderr, flush=True)
        self.logs.mkdir(parents=True, exist_ok=True)
        with open(self.logs / "build.log", "a") as f:
            f.write(time.strftime("%Y-%m-%d %H:%M:%S ") + line + "\n")

    # -- records ---------------------------------------------------------------------------
    def key(self, stage: Stage, dep_digests: dict[str, str]) -> dict:
        r = self.recipe
        return {
            "stage": stage.name,
            "params": stage.params(r),
            "code": _code_hash(stage.code),
            "tools": tool_versions(),
            "deps": dep_digests,
            "raw_inputs": _fingerprint(stage.raw_inputs(r), r.inputs_dir),
        }

    def check(self, stage: Stage, key_digest: str) -> tuple[str | None, dict | None]:
        """(None, record) when the stage's record is valid for ``key_digest``, else (reason,
        None)."""
        path = self.records / f"{stage.name}.json"
        if not path.exists():
            return "no record", None
        try:
            rec = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return "unreadable record", None
        if rec.get("record_version") != RECORD_VERSION or rec.get("key") != key_digest:
            return "inputs, parameters, code or tools changed", None
        files = _output_files(self.dir(stage.name), stage.volatile)
        if files != rec.get("outputs"):
            want = rec.get("outputs", {})
            bad = sorted(k for k in set(want) | set(files) if want.get(k) != files.get(k))
            return f"outputs changed or corrupt ({bad[0]}{' ...' if len(bad) > 1 else ''})", None
        return None, rec


def _stage_run(build: Build, stage: Stage, key: dict, key_digest: str, *, fresh: bool = False) -> dict:
    final = build.dir(stage.name)
    # Same parent (one rename moves it), same name (the scene writer names its folder).
    partial = final.parent / ".partial" / final.name
    record_path = build.records / f"{stage.name}.json"
    # The old record goes first: from here on the stage counts as not done.
    with contextlib.suppress(FileNotFoundError):
        record_path.unlink()
    tag = partial / ".key"
    if partial.exists() and (fresh or not (tag.exists() and tag.read_text() == key_digest)):
        _rmtree(partial)  # left by a build with other inputs (not resumable), or a forced rebuild
    resumed = partial.exists()
    partial.mkdir(parents=True, exist_ok=True)
    tag.write_text(key_digest)
    build.log("resuming" if resumed else "building")
    build.kill.at(stage.name, "start")
    t0 = time.perf_counter()
    summary = stage.run(build, partial) or {}
    build.kill.at(stage.name, "commit")
    tag.unlink()
    old = final.parent / ".partial" / f"{final.name}.old"
    _rmtree(old)
    if final.exists():
        final.rename(old)
    partial.rename(final)
    _rmtree(old)
    build.kill.at(stage.name, "record")
    files = _output_files(final, stage.volatile)
    seconds = time.perf_counter() - t0
    record = {
        "record_version": RECORD_VERSION,
        "stage": stage.name,
        "key": key_digest,
        "key_parts": key,
        "outputs": files,
        "outputs_digest": _digest(files),
        "summary": summary,
        "seconds": round(seconds, 3),
        "executor": build.executor.describe(),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if stage.post_commit:
        stage.post_commit(build)
    atomic_write_json(record_path, record)
    build.log(f"done in {seconds:.1f} s")
    return record


def run_build(recipe: Recipe, workdir: str | Path, *, until: str | None = None, rerun_from: str | None = None,
              overwrite: bool = False, executor=None, scheduler: str = "local", workers: int | None = None,
              kill: KillHook | None = None) -> BuildResult:  # fmt: skip
    """Build (or bring up to date) the scene of ``recipe`` in ``workdir``."""
    from .executor import make_executor

    names = stage_names()
    for opt, v in (("--until", until), ("--rerun-from", rerun_from)):
        if v is not None and v not in STAGES:
            raise InputError(f"{opt}: unknown stage {v!r}; stages are {', '.join(names)}")
    last = names.index(until) if until else len(names) - 1
    force_from = 0 if overwrite else (names.index(rerun_from) if rerun_from else len(names))
    workdir = Path(workdir)
    require_inputs(recipe)
    with workdir_lock(workdir):
        own = executor is None
        ex = make_executor(scheduler, workers) if own else make_executor(executor)
        try:
            build = Build(recipe, workdir, ex, kill or KillHook())
            for d in (build.root, build.dataset):
                if d.exists():  # left by a kill in the middle of a swap
                    for old in d.glob(".partial/*.old"):
                        _rmtree(old)
            result = BuildResult(recipe.scene, build.dataset)
            digests: dict[str, str] = {}
            build.log(f"executor {ex.describe()}")
            for i, name in enumerate(names[: last + 1]):
                stage = STAGES[name]
                build._stage = name
                missing = [d for d in stage.inputs() if d not in digests]
                if missing:
                    raise RuntimeError(f"stage {name} needs {missing} first")
                key = build.key(stage, {d: digests[d] for d in stage.inputs()})
                kd = _digest(key)
                reason, rec = (("forced", None) if i >= force_from else build.check(stage, kd))
                if reason is None:
                    build.log("up to date")
                    result.stages[name] = {"status": "cached", "seconds": 0.0, "summary": rec.get("summary", {})}
                else:
                    if reason not in ("no record", "forced"):
                        build.log(f"rebuilding: {reason}")
                    t0 = time.perf_counter()
                    rec = _stage_run(build, stage, key, kd, fresh=reason == "forced")
                    result.stages[name] = {"status": "built", "seconds": round(time.perf_counter() - t0, 3),
                                           "reason": reason, "summary": rec.get("summary", {})}  # fmt: skip
                digests[name] = rec["outputs_digest"]
            build._stage = ""
            atomic_write_json(build.root / "build.json", {"scene": recipe.scene, "stages": result.stages})
            return result
        finally:
            if own:
                ex.close()


# -- the standard stages ---------------------------------------------------------------------
def _asdict(x):
    return dataclasses.asdict(x) if x is not None else None


def _frames_params(r: Recipe) -> dict:
    from .frames import confs

    return {"sequences": [_asdict(s) for s in r.sequences], "frames": _asdict(r.frames),
            "camera": _asdict(r.camera), "masks": r.masks, "conf": confs["default"]}  # fmt: skip


def _frames_inputs(r: Recipe) -> list[Path]:
    from .recipe import list_images

    out = []
    for s in r.sequences:
        if s.images is not None:
            d = r.resolve(s.images)
            out += list_images(d) if d.is_dir() else [d]
        else:
            out.append(r.resolve(s.video))
        if r.masks is not None:
            md = r.resolve(r.masks.format(sequence=s.name))
            out += sorted(md.glob("*")) if md.is_dir() else []
    return out


def _frames_run(b: Build, out: Path) -> dict:
    from .frames import main

    main({}, b.recipe, out, executor=b.executor, checkpoint=b.checkpoint)
    info = json.loads((out / "frames.json").read_text())
    return {"frames": len(info["frames"]), "sequences": len(info["sequences"])}


def _sfm_conf(r: Recipe) -> dict:
    from .sfm import resolve_conf

    return resolve_conf(r.sfm.preset, dataclasses.asdict(r.sfm))


def _sfm_run(b: Build, out: Path) -> dict:
    from .sfm import main

    main(_sfm_conf(b.recipe), b.dir("frames"), out, executor=b.executor, checkpoint=b.checkpoint,
         log_dir=b.logs)  # fmt: skip
    s = json.loads((out / "sfm.json").read_text())
    b.log(f"registered {s['registered']}/{s['images']} frames, {len(s['models'])} model(s), "
          f"{s['kept']['points3D']} points, reprojection error {s['kept']['mean_reprojection_error_px']:.3f} px")  # fmt: skip
    return {k: s[k] for k in ("images", "registered", "registered_fraction", "kept")} | {"models": len(s["models"])}


def _georeg_conf(r: Recipe) -> dict:
    from .georeg import PRESETS

    conf = dict(PRESETS[r.georef.preset])
    for k, v in (("icp_voxels", r.georef.icp_voxels), ("sor_neighbors", r.georef.sor_neighbors),
                 ("sor_std_ratio", r.georef.sor_std_ratio)):  # fmt: skip
        if v is not None:
            conf[k] = v
    return conf


def _georeg_params(r: Recipe) -> dict:
    return {"conf": _georeg_conf(r), "location": _asdict(r.location), "georef": _asdict(r.georef)}


def _georeg_inputs(r: Recipe) -> list[Path]:
    g = r.georef
    out = []
    if g.lidar is not None:
        out += r.resolve_glob(g.lidar.files)
    if g.gcp is not None:
        out.append(r.resolve(g.gcp.file))
    if g.flightlog is not None:
        out += [r.resolve(g.flightlog.files.format(sequence=s.name)) for s in r.sequences]
    return out


def _georeg_run(b: Build, out: Path) -> dict:
    from .georeg import main

    main(_georeg_conf(b.recipe), b.recipe, b.dir("frames"), b.dir("sfm"), out, checkpoint=b.checkpoint,
         progress=b.log)  # fmt: skip
    g = json.loads((out / "georeg.json").read_text())
    res = g.get("residuals", {}).get("sfm_to_lidar_stable", {})
    if res:
        b.log(f"scale {g['sim3']['scale']:.5f}, SfM->LiDAR median {res.get('median_m', float('nan')):.3f} m")
    return {"scale": g["sim3"]["scale"], "residuals": g.get("residuals"), "init": (g.get("init") or {}).get("method")}


def _sparse_run(b: Build, out: Path) -> dict:
    from .sparse import main

    main(dataclasses.asdict(b.recipe.sparse), b.dir("frames"), b.dir("georeg"), out, executor=b.executor,
         checkpoint=b.checkpoint)  # fmt: skip
    s = json.loads((out / "sparse.json").read_text())
    cov = [f["coverage"] for f in s["frames"].values()]
    return {"points": s["points"], "frames": len(cov), "mean_coverage": sum(cov) / max(1, len(cov))}


def _dense_params(r: Recipe) -> dict:
    from .dense import dense_conf

    # The resolved conf: its back-end (CUDA or CPU) is part of the key. Masks come with the
    # frames stage's outputs (a dependency), so they are not repeated here.
    return {"conf": dense_conf(r), "lidar": _asdict(r.georef.lidar)}


def _dense_inputs(r: Recipe) -> list[Path]:
    lid = r.georef.lidar
    return r.resolve_glob(lid.files) if lid is not None and r.dense.preset != "none" else []


def _dense_run(b: Build, out: Path) -> dict:
    from .dense import main

    return main(b.recipe, b.dir("frames"), b.dir("sfm"), b.dir("georeg"), out, checkpoint=b.checkpoint,
                progress=b.log, log_dir=b.logs)  # fmt: skip


def _publish_params(r: Recipe) -> dict:
    from .publish import confs

    return {"scene": r.scene, "location": _asdict(r.location), "depth_range": r.depth_range,
            "gdem": _asdict(r.gdem), "georef": _asdict(r.georef), "sequences": [s.name for s in r.sequences],
            "recipe": r.path.name if r.path else None, "conf": confs["default"]}  # fmt: skip


def _publish_run(b: Build, out: Path) -> dict:
    from .publish import main

    dense = b.dir("dense") if "dense" in STAGES else None
    main({}, b.recipe, b.dir("frames"), b.dir("sfm"), b.dir("georeg"), b.dir("sparse"), out,
         dense_dir=dense, executor=b.executor, checkpoint=b.checkpoint)  # fmt: skip
    rep = json.loads((out / "qa" / "report.json").read_text())
    return {"frames": rep["frames"]}


def _publish_dir(b: Build) -> Path:
    return b.dataset / b.recipe.scene


def _publish_index(b: Build) -> None:
    from .. import PROTOCOL_VERSION

    scenes = sorted(p.name for p in b.dataset.iterdir() if (p / "MANIFEST.json").exists() and not p.name.startswith("."))
    write_dataset_index(b.dataset, scenes, protocol_version=PROTOCOL_VERSION)


_COMMON = ("uavid3d.builder.recipe", "uavid3d.builder.common", "uavid3d.store", "uavid3d.camera")
register_stage(Stage("frames", (), ("uavid3d.builder.frames", *_COMMON), _frames_params, _frames_run, _frames_inputs))
register_stage(Stage("sfm", ("frames",), ("uavid3d.builder.sfm", *_COMMON), lambda r: _sfm_conf(r), _sfm_run,
                     volatile=("database.db",)))  # fmt: skip
register_stage(Stage("georeg", ("frames", "sfm"), ("uavid3d.builder.georeg", "uavid3d.builder.frames", *_COMMON),
                     _georeg_params, _georeg_run, _georeg_inputs))  # fmt: skip
register_stage(Stage("sparse", ("frames", "georeg"), ("uavid3d.builder.sparse", "uavid3d.project", *_COMMON),
                     lambda r: dataclasses.asdict(r.sparse), _sparse_run))  # fmt: skip
# Every module of uavid3d.mvs (as the MVS stage's own record hashes them), listed without
# importing the package.
_MVS = tuple(f"uavid3d.mvs.{p.stem}" for p in
             sorted(Path(importlib.util.find_spec("uavid3d.mvs").submodule_search_locations[0]).glob("*.py"))
             if p.stem != "__init__")  # fmt: skip
register_stage(Stage("dense", ("frames", "sfm", "georeg"), ("uavid3d.builder.dense", "uavid3d.project", *_MVS, *_COMMON),
                     _dense_params, _dense_run, _dense_inputs))  # fmt: skip
register_stage(Stage("publish", ("frames", "sfm", "georeg", "sparse"), ("uavid3d.builder.publish", *_COMMON),
                     _publish_params, _publish_run, lambda r: [], _publish_dir, _publish_index,
                     optional_deps=("dense",)))  # fmt: skip
