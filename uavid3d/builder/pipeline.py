"""The stage runner: ``frames -> sfm -> georeg -> sparse -> dense -> publish`` for one recipe.

Layout of a work folder::

    WORKDIR/.lock                          held (flock) by the one builder using WORKDIR
    WORKDIR/build/<scene>/<stage>/         a finished stage's outputs
    WORKDIR/build/<scene>/.partial/<stage> a stage being built (kept for resuming)
    WORKDIR/build/<scene>/records/<stage>.json
    WORKDIR/build/<scene>/logs/            build.log, colmap.log
    WORKDIR/dataset/<scene>/               the published scene (canonical layout)
    WORKDIR/dataset/dataset.json

**Records** (:mod:`uavid3d.records`). A stage is done when its record exists and is valid:
the record holds a key (sha256 over the stage's parameters, the source of its module and of
every uavid3d module that imports, the versions of the tools whose output it writes, the raw
input files' size and mtime, and the output digests of the stages it reads) and the sha256 of
every output file. On the next run a stage is skipped when its key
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

New stages register with :func:`register_stage`, as the standard ones do in :mod:`.stages`:
``register_stage(Stage("dense", ("frames", "sfm", "georeg"), ...), after="sparse")``; the
publish stage reads it as an optional dependency and takes ``dense/depth/<frame_id>.npy`` (or
``dense/depth/<sequence>/<frame_id>.npy``) for the frames the recipe marks dense.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import shutil
import signal
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .. import records
from ..errors import InputError
from ..store import atomic_write_json
from ..versions import versions
from .common import TOOLS, BuildError
from .inputs import require_inputs
from .recipe import Recipe

__all__ = ["Stage", "STAGES", "register_stage", "Build", "run_build", "workdir_lock",
           "stage_names", "KillHook", "BuildResult", "QaRefused"]  # fmt: skip

log = logging.getLogger(__name__)


@dataclass
class Stage:
    """One stage. ``run(build, out) -> summary`` writes into ``out``; ``params(recipe)`` is
    what the stage's output depends on; ``raw_inputs(recipe)`` the input files it reads;
    ``code`` the modules it runs (their imports are followed: see :meth:`modules`)."""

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
    # A quality gate on the stage's (valid) output: the failures, one line each; the build
    # stops there unless it runs with accept_qa (the stage's output is kept either way).
    gate: Callable[[Build], list[str]] | None = None

    def inputs(self) -> tuple[str, ...]:
        return self.deps + tuple(d for d in self.optional_deps if d in STAGES)

    def modules(self) -> tuple[str, ...]:
        """The uavid3d modules whose source is part of the stage's key: ``code`` and every
        module they import, transitively."""
        return records.imported_modules(*self.code)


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
        log.warning("UAVID3D_KILL_AT: killing the build at %s", where)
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

    def __init__(self, recipe: Recipe, workdir: Path, executor, kill: KillHook, accept_qa: bool = False):
        self.recipe = recipe
        self.accept_qa = accept_qa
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
        """A progress line: into ``logs/build.log`` (timestamped) and to the log."""
        line = f"[{self.recipe.scene}] {self._stage}: {msg}" if self._stage else f"[{self.recipe.scene}] {msg}"
        log.info(line)
        self.logs.mkdir(parents=True, exist_ok=True)
        with open(self.logs / "build.log", "a") as f:
            f.write(time.strftime("%Y-%m-%d %H:%M:%S ") + line + "\n")

    # -- records ---------------------------------------------------------------------------
    def key(self, stage: Stage, dep_digests: dict[str, str]) -> dict:
        r = self.recipe
        return {
            "stage": stage.name,
            "params": stage.params(r),
            "code": records.code_hash(stage.modules()),
            "tools": versions(TOOLS, runtime=False),
            "deps": dep_digests,
            "raw_inputs": records.fingerprint(stage.raw_inputs(r), r.inputs_dir),
        }

    def check(self, stage: Stage, key_digest: str) -> tuple[str | None, dict | None]:
        """(None, record) when the stage's record is valid for ``key_digest``, else (reason,
        None)."""
        reason, rec = records.read_record(self.records / f"{stage.name}.json", key_digest)
        if rec is not None:
            reason = records.changed_outputs(rec.get("outputs", {}), records.output_files(self.dir(stage.name), stage.volatile))
        return (reason, None) if reason else (None, rec)


def _rmtree(p: Path) -> None:
    if p.exists():
        shutil.rmtree(p)


def _open_partial(build: Build, stage: Stage, key_digest: str, fresh: bool) -> Path:
    """The stage's ``.partial`` folder, kept from a killed run with the same key (resumed),
    else new. The old record goes first: from here on the stage counts as not done."""
    final = build.dir(stage.name)
    # Same parent (one rename moves it), same name (the scene writer names its folder).
    partial = final.parent / ".partial" / final.name
    with contextlib.suppress(FileNotFoundError):
        (build.records / f"{stage.name}.json").unlink()
    tag = partial / ".key"
    if partial.exists() and (fresh or not (tag.exists() and tag.read_text() == key_digest)):
        _rmtree(partial)  # left by a build with other inputs (not resumable), or a forced rebuild
    build.log("resuming" if partial.exists() else "building")
    partial.mkdir(parents=True, exist_ok=True)
    tag.write_text(key_digest)
    return partial


def _commit(partial: Path, final: Path) -> None:
    """Move the finished outputs into place with one rename (the old ones aside first)."""
    (partial / ".key").unlink()
    old = final.parent / ".partial" / f"{final.name}.old"
    _rmtree(old)
    if final.exists():
        final.rename(old)
    partial.rename(final)
    _rmtree(old)


def _stage_run(build: Build, stage: Stage, key: dict, key_digest: str, *, fresh: bool = False) -> dict:
    final = build.dir(stage.name)
    partial = _open_partial(build, stage, key_digest, fresh)
    build.kill.at(stage.name, "start")
    t0 = time.perf_counter()
    summary = stage.run(build, partial) or {}
    build.kill.at(stage.name, "commit")
    _commit(partial, final)
    build.kill.at(stage.name, "record")
    files = records.output_files(final, stage.volatile)
    seconds = time.perf_counter() - t0
    if stage.post_commit:
        stage.post_commit(build)
    record = records.write_record(build.records / f"{stage.name}.json", key_digest, files, stage=stage.name,
                                  key_parts=key, outputs_digest=records.digest(files), summary=summary,
                                  seconds=round(seconds, 3), executor=build.executor.describe(),
                                  finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"))  # fmt: skip
    build.log(f"done in {seconds:.1f} s")
    return record


def _stage_names(until: str | None, rerun_from: str | None, overwrite: bool) -> tuple[list[str], int]:
    """The stages to bring up to date and the index of the first one rebuilt regardless."""
    names = stage_names()
    for opt, v in (("--until", until), ("--rerun-from", rerun_from)):
        if v is not None and v not in STAGES:
            raise InputError(f"{opt}: unknown stage {v!r}; stages are {', '.join(names)}")
    last = names.index(until) if until else len(names) - 1
    force_from = 0 if overwrite else (names.index(rerun_from) if rerun_from else len(names))
    return names[: last + 1], force_from


def _drop_swap_leftovers(build: Build) -> None:
    for d in (build.root, build.dataset):
        if d.exists():  # left by a kill in the middle of a swap
            for old in d.glob(".partial/*.old"):
                _rmtree(old)


def _bring_up_to_date(build: Build, stage: Stage, digests: dict[str, str], forced: bool) -> tuple[dict, dict]:
    """(record, result entry) of one stage: its valid record, or the one of a fresh run."""
    missing = [d for d in stage.inputs() if d not in digests]
    if missing:
        raise RuntimeError(f"stage {stage.name} needs {missing} first")
    key = build.key(stage, {d: digests[d] for d in stage.inputs()})
    kd = records.digest(key)
    reason, rec = ("forced", None) if forced else build.check(stage, kd)
    if reason is None:
        build.log("up to date")
        return rec, {"status": "cached", "seconds": 0.0, "summary": rec.get("summary", {})}
    if reason not in ("no record", "forced"):
        build.log(f"rebuilding: {reason}")
    t0 = time.perf_counter()
    rec = _stage_run(build, stage, key, kd, fresh=reason == "forced")
    return rec, {"status": "built", "seconds": round(time.perf_counter() - t0, 3), "reason": reason,
                 "summary": rec.get("summary", {})}  # fmt: skip


class QaRefused(BuildError):
    """A stage's output failed its quality gate: nothing after it was built or published.
    ``lines``: the failures, one per line."""

    def __init__(self, scene: str, stage: str, lines: list[str]):
        self.scene, self.stage, self.lines = scene, stage, list(lines)
        super().__init__(f"{scene}: {stage} failed the quality gate (--accept-qa publishes it marked as such): "
                         + " | ".join(lines))  # fmt: skip

    def __reduce__(self):  # crosses process pools (the demo's workers, Dask) intact
        return (QaRefused, (self.scene, self.stage, self.lines))


def _apply_gate(build: Build, stage: Stage, entry: dict) -> None:
    failures = stage.gate(build) if stage.gate is not None else []
    if not failures:
        return
    entry["qa_failures"] = failures
    if not build.accept_qa:
        for line in failures:
            build.log(f"QA FAILED {line}")
        raise QaRefused(build.recipe.scene, stage.name, failures)
    build.log(f"QA failed, accepted (--accept-qa): {' | '.join(failures)}")


def run_build(recipe: Recipe, workdir: str | Path, *, until: str | None = None, rerun_from: str | None = None,
              overwrite: bool = False, executor=None, scheduler: str = "local", workers: int | None = None,
              kill: KillHook | None = None, accept_qa: bool = False) -> BuildResult:  # fmt: skip
    """Build (or bring up to date) the scene of ``recipe`` in ``workdir``. A stage whose gate
    fails stops the build with :class:`QaRefused` unless ``accept_qa``."""
    from .executor import make_executor

    names, force_from = _stage_names(until, rerun_from, overwrite)
    workdir = Path(workdir)
    require_inputs(recipe)
    with workdir_lock(workdir):
        own = executor is None
        ex = make_executor(scheduler, workers) if own else make_executor(executor)
        try:
            build = Build(recipe, workdir, ex, kill or KillHook(), accept_qa)
            _drop_swap_leftovers(build)
            result = BuildResult(recipe.scene, build.dataset)
            digests: dict[str, str] = {}
            build.log(f"executor {ex.describe()}")
            for i, name in enumerate(names):
                build._stage = name
                rec, result.stages[name] = _bring_up_to_date(build, STAGES[name], digests, i >= force_from)
                digests[name] = rec["outputs_digest"]
                _apply_gate(build, STAGES[name], result.stages[name])
            build._stage = ""
            atomic_write_json(build.root / "build.json", {"scene": recipe.scene, "stages": result.stages})
            return result
        finally:
            if own:
                ex.close()


# The standard stages register themselves (after the runner above is defined).
from . import stages as _stages  # noqa: E402, F401
