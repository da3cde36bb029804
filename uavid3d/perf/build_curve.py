"""The build cost curve (``uavid3d perf --build``): one synthetic preset built at growing frame
counts, per stage seconds per frame and peak memory, with the global and the incremental
mapper, and every registered camera centre against the synthetic truth.

**What is built.** One scene of the preset (default ``<preset>-a``) through the whole pipeline
(or up to ``until``), from the preset's own recipe with the frame size overridden. With
``flat-urban`` (the default) that is ``flat-urban-a``, the UAVid Germany-like suburb flown as a
forward pass (2.5 m a frame) plus an orbit: the two flight shapes real UAVid scenes combine,
so retrieval has loops (the orbit comes round every ~120 frames) and cross-sequence links to
find. ``N`` frames per scene are ``N / 2`` per sequence: at 384 the forward pass is 480 m long
and stays inside the 500 m wide settlement (the world's area grows to cover the views,
``synth.world._plan_flights``); a single 384-frame forward pass (960 m) would run ~230 m past
the houses at both ends, over fields. Only the scene's sequences are rendered (the world, its
LiDAR, GDEM and GCPs are the whole preset's, so those files are the whole world's).

**Mappers.** ``global`` and ``incremental`` set the recipe's ``sfm.mapper`` and nothing else:
features, sequential overlap within a sequence and the local vocabulary tree across (the
retrieval-limited matching of :mod:`uavid3d.builder.sfm`) are the same for both, so the
difference is the mapper's alone.

**Figures.** Seconds per stage are the build records' (``records/<stage>.json`` ``seconds``,
wall clock of the stage's run), divided by ``N``. Peak memory: each stage runs in a fresh
spawned process (``run_build(until=stage)``; the earlier stages come from the cache), which
reports ``max(VmHWM, ru_maxrss(RUSAGE_CHILDREN))``: the largest single process of the stage
(the builder's ``local`` executor, used here, runs every task in that one process). ``VmHWM``,
not ``ru_maxrss``, for the process itself: a spawned process's ``ru_maxrss`` starts at its
parent's size. ``start_mb`` is the same figure before the build starts (interpreter +
imports). The parent also samples the resident memory of the process and its descendants,
summed, every half second (``sampled_tree_mb``), and stops the stage (its point fails, the
curve goes on) when the machine runs short (``reserve_mb``) or the tree passes
``memory_limit_mb``. CPU seconds (user + system, the process and its children) come from the
same ``getrusage``. Camera centres: :func:`uavid3d.perf.geometry.camera_errors` on the georeg
model (whose poses are the published ones); registration = registered / frames.

**Resume.** Synthesized worlds are kept once their ``world.json`` exists; builds are the
builder's (cached stages are skipped); a stage's memory and CPU figures are kept in
``<workdir>/perf/<stage>.json`` tied to its record, so a rerun reports them again without
rebuilding. What an interrupted run left of a stage (``.partial/<stage>``) is discarded: a
resumed stage's record would time only the rest. Layout under ``out``:
``raw/<preset>-<H>x<W>-s<seed>-f<N/2>-<scene>/`` (synth), ``work/<preset>-<H>x<W>-s<seed>-<mapper>-n<N>/``
(a build's workdir), ``build_curve.json``, ``build_curve.md``, ``build_curve.png``
(:mod:`uavid3d.perf.build_plot`).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from ..errors import InputError, UavidError

__all__ = [
    "build_curve",
    "curve_recipe",
    "curve_case",
    "MAPPERS",
    "MEMORY_METHOD",
    "REFERENCE_FRAMES",
    "summarize",
]

log = logging.getLogger(__name__)

MAPPERS = ("global", "incremental")
# The target: cost per frame at the largest size at most twice the cost at 48 frames.
REFERENCE_FRAMES = 48
# The memory guard's default: a stage process holding > 2 GB is stopped when the machine gets
# below this much available memory (the fusion of the dense stage grows with the frames).
RESERVE_MB = 1500.0
MEMORY_METHOD = ("peak RSS of a fresh spawned process per stage (earlier stages from the cache): "
                 "max(VmHWM of the process, ru_maxrss of its largest child), i.e. the largest single "
                 "process; local executor")  # fmt: skip


def _recipe_file(preset: str) -> Path:
    from ..demo import recipes_dir

    f = recipes_dir() / f"{preset}.yaml"
    if not f.exists():
        raise InputError(f"{f}: no recipe for preset {preset!r}; presets with recipes: "
                         f"{sorted(p.stem for p in f.parent.glob('*.yaml'))}")  # fmt: skip
    return f


def curve_recipe(preset: str, raw, size, mapper: str, scene: str | None = None,
                 fusion_upsample: int | None = None):  # fmt: skip
    """The recipe of ``scene`` (default ``<preset>-a``) on the synthesized ``raw`` folder, at
    frame ``size`` (H, W), with ``sfm.mapper`` = ``mapper`` (and ``dense.fusion_upsample``
    where given: the fused cloud, the dense stage's peak memory, is ~4x smaller at 1 than at
    the default 2)."""
    from ..builder.recipe import load_recipes

    if mapper not in MAPPERS:
        raise InputError(f"--mappers: unknown mapper {mapper!r}; choose from {', '.join(MAPPERS)}")
    recipes = load_recipes(_recipe_file(preset), inputs=raw)
    scene = scene or f"{preset}-a"
    by = {r.scene: r for r in recipes}
    if scene not in by:
        raise InputError(f"{_recipe_file(preset)}: no scene {scene!r}; scenes: {sorted(by)}")
    r = by[scene]
    r.frames.size = [int(size[0]), int(size[1])]
    r.sfm.mapper = mapper
    if fusion_upsample is not None:
        r.dense.fusion_upsample = int(fusion_upsample)
    return r


def _frames_per_sequence(preset: str, scene: str | None, n: int) -> int:
    nseq = len(curve_recipe(preset, ".", (16, 16), MAPPERS[0], scene).sequences)
    if n % nseq or n // nseq < 2:
        raise InputError(f"--sizes: {n} frames per scene do not split into {nseq} sequences of >= 2 frames "
                         f"(use a multiple of {nseq}, at least {2 * nseq})")  # fmt: skip
    return n // nseq


def _synth(out: Path, preset: str, seed: int, per_seq: int, size, scene: str, seqs: list[str]) -> Path:
    """The world with only ``scene``'s sequences ``seqs`` rendered (its files are byte for byte
    the whole world's: ``generate(sequences=...)``; the other scenes' frames would cost a third
    more)."""
    from ..synth import generate

    raw = out / "raw" / f"{preset}-{size[0]}x{size[1]}-s{seed}-f{per_seq}-{scene}"
    if not (raw / "world.json").exists():
        log.info(
            "build curve: synthesizing %s (%s), %d frames per sequence at %dx%d", preset, ", ".join(seqs), per_seq, *size
        )
        generate(preset, raw, seed=seed, frames=per_seq, size=size, progress=False, sequences=seqs)
    return raw


def _proc_mb(path: str, field: str) -> float | None:
    """A ``field: <n> kB`` line of a ``/proc`` file (``status``, ``meminfo``) in MB; None when
    the file or the field is missing (a process that has exited, or not Linux)."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        pass
    return None


def _hwm_mb() -> float:
    """Peak resident set of this process in MB: ``VmHWM`` (per address space, so a spawned
    process starts from its own, where ``ru_maxrss`` keeps the parent's size at the fork)."""
    import resource

    hwm = _proc_mb("/proc/self/status", "VmHWM")
    return hwm if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _stage_child(spec: dict, stage: str) -> dict:
    """In a fresh process: bring the build up to ``stage``; its statuses and resource use."""
    import resource

    from ..builder.pipeline import run_build

    start, start_mb = resource.getrusage(resource.RUSAGE_SELF), _hwm_mb()
    recipe = curve_recipe(spec["preset"], spec["raw"], spec["size"], spec["mapper"], spec["scene"],
                          spec.get("fusion_upsample"))  # fmt: skip
    res = run_build(recipe, spec["workdir"], until=stage, accept_qa=True)
    me, ch = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime - start.ru_utime - start.ru_stime
    self_mb, children_mb = _hwm_mb(), ch.ru_maxrss / 1024
    return {
        "status": {k: v["status"] for k, v in res.stages.items()},
        "qa_failures": res.stages[stage].get("qa_failures", []),
        "peak_mb": round(max(self_mb, children_mb), 1),
        "self_mb": round(self_mb, 1),
        "children_mb": round(children_mb, 1),
        "start_mb": round(start_mb, 1),
        "cpu_s": round(cpu, 3),
    }


def _child_main(conn, spec: dict, stage: str, level: int) -> None:
    """Entry point of the spawned stage process: the result (or the error) down ``conn``."""
    from ..logs import to_stderr

    to_stderr(level)
    try:
        conn.send(("ok", _stage_child(spec, stage)))
    except BaseException as e:  # noqa: BLE001 (handed to the parent, which raises it)
        try:
            conn.send(("error", e))
        except Exception:  # noqa: BLE001 (an exception that does not pickle)
            conn.send(("error", RuntimeError(f"{type(e).__name__}: {e}")))


def _tree_rss_mb(pid: int) -> float:
    """Resident memory (MB) of a process and its descendants, from ``/proc``."""
    total, todo = 0.0, [pid]
    while todo:
        q = todo.pop()
        total += _proc_mb(f"/proc/{q}/status", "VmRSS") or 0.0
        try:
            for t in Path(f"/proc/{q}/task").iterdir():
                todo += [int(c) for c in (t / "children").read_text().split()]
        except (OSError, ValueError):
            continue
    return total


def _mem_available_mb() -> float | None:
    return _proc_mb("/proc/meminfo", "MemAvailable")


class StageStopped(UavidError):
    """A stage process was stopped by the memory guard, or died (e.g. killed by the OS)."""


def _in_fresh_process(spec: dict, stage: str, guard: dict) -> dict:
    """``_stage_child`` in a new spawned process, watched every half second: its tree's
    resident memory is sampled (``sampled_tree_mb``, the whole tree, summed) and the process is
    killed when the machine has less than ``guard["reserve_mb"]`` available or the tree holds
    more than ``guard["limit_mb"]`` (a stage must not take a shared machine down)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    level = logging.getLogger("uavid3d").getEffectiveLevel()
    proc = ctx.Process(target=_child_main, args=(send, spec, stage, level), daemon=False)
    proc.start()
    send.close()
    peak, why = 0.0, None
    try:
        while not recv.poll(0.5):
            if not proc.is_alive():
                break
            rss, avail = _tree_rss_mb(proc.pid), _mem_available_mb()
            peak = max(peak, rss)
            if guard.get("limit_mb") and rss > guard["limit_mb"]:
                why = f"its processes hold {rss:.0f} MB > the limit of {guard['limit_mb']:.0f} MB"
            elif (
                avail is not None and avail < guard.get("reserve_mb", 0) and rss > 2048
            ):  # ours to blame
                why = f"the machine has {avail:.0f} MB available (< {guard['reserve_mb']:.0f} MB) at {rss:.0f} MB"
            if why:
                proc.kill()
                raise StageStopped(f"stopped by the memory guard: {why}")
        msg = (
            recv.recv()
            if recv.poll()
            else ("error", StageStopped(f"the stage process died (exit {proc.exitcode})"))
        )
    finally:
        proc.join()
        recv.close()
    if msg[0] == "error":
        raise msg[1]
    return {**msg[1], "sampled_tree_mb": round(peak, 1)}


def _drop_partial(recipe, workdir: Path, stage: str) -> None:
    """Remove what an interrupted run left of ``stage`` (``.partial/<stage>``): the builder
    would resume it, and the record would then time only the rest; a benchmark times a stage
    whole."""
    import shutil

    from ..builder.executor import LocalExecutor
    from ..builder.pipeline import Build, KillHook

    final = Build(recipe, workdir, LocalExecutor(), KillHook("")).dir(stage)
    partial = final.parent / ".partial" / final.name
    if partial.exists():
        log.info("build curve: discarding %s (left by an interrupted run; timed whole)", partial)
        shutil.rmtree(partial)


def _cached_prefix(recipe, workdir: Path, names: list[str]) -> dict[str, list[str]]:
    """The leading stages of ``names`` whose records are valid, as the builder decides it
    (:meth:`Build.key` / :meth:`Build.check`), each with its gate's failures; read only, so a
    rerun of a finished curve spawns no process per stage."""
    from .. import records
    from ..builder.executor import LocalExecutor
    from ..builder.pipeline import STAGES, Build, KillHook

    b = Build(recipe, workdir, LocalExecutor(), KillHook(""), accept_qa=True)
    digests: dict[str, str] = {}
    done: dict[str, list[str]] = {}
    for name in names:
        st = STAGES[name]
        if any(d not in digests for d in st.inputs()):
            break
        reason, rec = b.check(st, records.digest(b.key(st, {d: digests[d] for d in st.inputs()})))
        if reason is not None:
            break
        digests[name] = rec["outputs_digest"]
        done[name] = st.gate(b) if st.gate is not None else []
    return done


def _stage_figures(
    workdir: Path, scene: str, stage: str, status: str, qa: list[str], child: dict | None
) -> dict:
    """Seconds from the stage's record; memory and CPU from this run's child when it built the
    stage, else from the figures kept beside the record when they belong to it."""
    rec = json.loads((workdir / "build" / scene / "records" / f"{stage}.json").read_text())
    kept = workdir / "perf" / f"{stage}.json"
    tag = {"key": rec["key"], "finished": rec.get("finished")}
    fig = {
        "seconds": float(rec["seconds"]),
        "status": status,
        "qa_failures": qa,
        "finished": tag["finished"],
    }
    if status == "built":
        others = [s for s, st in child["status"].items() if st == "built" and s != stage]
        keys = ("peak_mb", "self_mb", "children_mb", "start_mb", "cpu_s", "sampled_tree_mb")
        mem = {k: child[k] for k in keys}
        mem["shared_with"] = others  # earlier stages rebuilt in the same process (stale cache)
        from ..store import atomic_write_json

        atomic_write_json(kept, {**tag, **mem})
        fig.update(mem)
    elif (
        kept.exists() and {k: v for k, v in json.loads(kept.read_text()).items() if k in tag} == tag
    ):
        fig.update({k: v for k, v in json.loads(kept.read_text()).items() if k not in tag})
    else:
        fig.update(peak_mb=None, cpu_s=None)  # built before this harness measured it
    return fig


def _camera_figures(root: Path, gt_scene: Path) -> dict:
    from .geometry import camera_errors

    if not (root / "georeg" / "georeg.json").exists():
        return {}
    ce = camera_errors(root, gt_scene)
    e = np.asarray(ce["errors_m"], float)
    stats = None if not len(e) else {"median": float(np.median(e)), "p90": float(np.percentile(e, 90)),
                                     "max": float(e.max())}  # fmt: skip
    return {"registered": ce["registered"], "frames_built": ce["frames"],
            "registered_fraction": ce["registered"] / max(1, ce["frames"]), "camera_error_m": stats,
            "sequences": ce["sequences"]}  # fmt: skip


def _refresh(workdir: Path, scene: str, stages: dict[str, dict]) -> dict[str, dict]:
    """The figures again for the stages a later stage's process rebuilt (their key changed in
    between, e.g. the code): seconds of the new record, memory unknown (``rebuilt_in``)."""
    out = {}
    for stage, fig in stages.items():
        rec = json.loads((workdir / "build" / scene / "records" / f"{stage}.json").read_text())
        if rec.get("finished") == fig["finished"]:
            out[stage] = fig
            continue
        by = next((s for s, f in stages.items() if stage in f.get("shared_with", [])), None)
        out[stage] = {
            **_stage_figures(workdir, scene, stage, "rebuilt", fig["qa_failures"], None),
            "rebuilt_in": by,
        }
    return out


def curve_case(out: Path, *, preset: str, mapper: str, n: int, size, seed: int, scene: str | None = None,
               until: str | None = None, guard: dict | None = None, fusion_upsample: int | None = None) -> dict:  # fmt: skip
    """One point of the curve: synthesize (unless kept), build stage by stage, measure
    (``guard``: the memory guard of :func:`_in_fresh_process`)."""
    guard = {"reserve_mb": RESERVE_MB} if guard is None else guard
    from ..builder.common import BuildError
    from ..builder.pipeline import stage_names

    names = stage_names()
    names = names[: names.index(until) + 1] if until else names
    per_seq = _frames_per_sequence(preset, scene, n)
    probe = curve_recipe(preset, ".", size, mapper, scene)  # its scene and sequences, before the world exists
    raw = _synth(out, preset, seed, per_seq, size, probe.scene, [q.name for q in probe.sequences])
    recipe = curve_recipe(preset, raw, size, mapper, scene, fusion_upsample)
    fu = "" if fusion_upsample is None else f"-fu{int(fusion_upsample)}"
    workdir = (out / "work" / f"{preset}-{size[0]}x{size[1]}-s{seed}-{mapper}-n{n}{fu}").resolve()
    spec = {"preset": preset, "raw": str(raw.resolve()), "size": list(size), "mapper": mapper,
            "scene": recipe.scene, "workdir": str(workdir), "fusion_upsample": fusion_upsample}  # fmt: skip
    row = {"mapper": mapper, "frames": n, "frames_per_sequence": per_seq, "scene": recipe.scene,
           "workdir": str(workdir), "status": "ok", "stages": {}}  # fmt: skip
    cached = _cached_prefix(recipe, workdir, names)
    for stage in names:
        t0, child = time.perf_counter(), None
        if stage not in cached:
            try:
                _drop_partial(recipe, workdir, stage)
                child = _in_fresh_process(spec, stage, guard)
            except (BuildError, StageStopped) as e:  # the work failed (bad input still raises)
                row.update(status="failed", error=f"{stage}: {e}")
                log.warning("build curve: %s mapper, %d frames: %s failed: %s", mapper, n, stage, e)
                break
        status, qa = (
            ("cached", cached[stage])
            if child is None
            else (child["status"][stage], child["qa_failures"])
        )
        fig = row["stages"][stage] = _stage_figures(workdir, recipe.scene, stage, status, qa, child)
        log.info("build curve: %s mapper, %d frames: %s %s, %.1f s (%.3f s/frame), peak %s MB (%.0f s here)",
                 mapper, n, stage, fig["status"], fig["seconds"], fig["seconds"] / n, fig["peak_mb"],
                 time.perf_counter() - t0)  # fmt: skip
    done = row["stages"] = _refresh(workdir, recipe.scene, row["stages"])
    row["complete"] = row["status"] == "ok" and list(done) == names
    row["whole_s"] = round(sum(f["seconds"] for f in done.values()), 3)
    row["whole_s_per_frame"] = row["whole_s"] / n if row["complete"] else None
    peaks = [f["peak_mb"] for f in done.values() if f.get("peak_mb") is not None]
    row["peak_mb"] = max(peaks) if peaks else None
    row.update(_camera_figures(workdir / "build" / recipe.scene, raw / "gt" / recipe.scene))
    return row


def whole_cpu_s_per_frame(r: dict) -> float | None:
    """CPU seconds (user + system of the stage processes and their children) per frame of a
    complete row: the cost that other jobs on the machine do not inflate the way they inflate
    wall seconds. None where a stage's CPU time is unknown (built before the harness measured
    it, or rebuilt inside a later stage's process)."""
    if not r["complete"]:
        return None
    cpu = [f.get("cpu_s") for f in r["stages"].values()]
    return None if any(c is None for c in cpu) else sum(cpu) / r["frames"]


def summarize(rows: list[dict]) -> dict:
    """Per mapper: whole-build cost per frame at the largest complete size over the cost at
    :data:`REFERENCE_FRAMES` (or the smallest complete size), in wall and in CPU seconds, and
    the issue's targets there (None: not measured, e.g. a curve run ``--until`` before the
    georeferencing has no camera figures)."""
    out = {}
    for mapper in dict.fromkeys(r["mapper"] for r in rows):
        done = sorted(
            (r for r in rows if r["mapper"] == mapper and r["complete"]), key=lambda r: r["frames"]
        )
        if len(done) < 2:
            continue
        # the largest size against the reference (never against itself: then the smallest)
        ref = next((r for r in done[:-1] if r["frames"] == REFERENCE_FRAMES), done[0])
        top = done[-1]
        ratio = (
            top["whole_s_per_frame"] / ref["whole_s_per_frame"]
            if ref["whole_s_per_frame"]
            else None
        )
        c_top, c_ref = whole_cpu_s_per_frame(top), whole_cpu_s_per_frame(ref)
        cpu_ratio = c_top / c_ref if c_top is not None and c_ref else None
        ce, reg = top.get("camera_error_m") or {}, top.get("registered_fraction")
        out[mapper] = {"ref_frames": ref["frames"], "top_frames": top["frames"], "ratio": ratio,
                       "cpu_ratio": cpu_ratio,
                       "targets": {"ratio_at_most_2": None if ratio is None else ratio <= 2.0,
                                   "cpu_ratio_at_most_2": None if cpu_ratio is None else cpu_ratio <= 2.0,
                                   "registered_at_least_95pct": None if reg is None else reg >= 0.95,
                                   "all_centres_within_0.1m": None if ce.get("max") is None else ce["max"] <= 0.1}}  # fmt: skip
    return out


def build_curve(out, *, preset: str = "flat-urban", sizes=(24, 48, 96, 192, 384), mappers=MAPPERS,
                size=None, seed: int = 0, scene: str | None = None, until: str | None = None,
                memory_limit_mb: float | None = None, reserve_mb: float = RESERVE_MB,
                fusion_upsample: int | None = None) -> dict:  # fmt: skip
    """The whole curve into ``out`` (see the module docstring); every mapper at every size, the
    first mapper at all sizes first. ``build_curve.json``/``.md``/``.png`` are rewritten after
    each point, so an interrupted run leaves the points it finished. A stage process is
    stopped (its point fails) when it holds more than ``memory_limit_mb`` or the machine gets
    below ``reserve_mb`` available. ``fusion_upsample``: the dense stage's, at every size (default
    the recipe's)."""
    from ..builder.pipeline import stage_names
    from ..demo import DEMO_SIZE
    from ..store import atomic_write_bytes, atomic_write_json
    from .build_plot import markdown_table, plot_curve

    out = Path(out)
    size = tuple(int(v) for v in (size or DEMO_SIZE))
    sizes, mappers = sorted({int(n) for n in sizes}), list(dict.fromkeys(mappers))
    for m in mappers:
        curve_recipe(preset, ".", size, m, scene)  # bad mapper, preset or scene: before any work
    for n in sizes:
        _frames_per_sequence(preset, scene, n)
    if until is not None and until not in stage_names():
        raise InputError(f"--until: unknown stage {until!r}; stages are {', '.join(stage_names())}")
    names = stage_names()
    guard = {"limit_mb": memory_limit_mb, "reserve_mb": reserve_mb}
    if fusion_upsample is not None and int(fusion_upsample) < 1:
        raise InputError(f"--fusion-upsample: expected an integer >= 1, got {fusion_upsample}")
    res = {"preset": preset, "scene": scene or f"{preset}-a", "seed": seed, "size": list(size), "sizes": sizes,
           "fusion_upsample": fusion_upsample,
           "mappers": list(mappers), "stages": names[: names.index(until) + 1] if until else names,
           "memory_method": MEMORY_METHOD, "memory_guard": guard, "rows": [], "summary": {}}  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    for mapper in mappers:
        for n in sizes:
            res["rows"].append(curve_case(out, preset=preset, mapper=mapper, n=n, size=size, seed=seed,
                                          scene=scene, until=until, guard=guard,
                                          fusion_upsample=fusion_upsample))  # fmt: skip
            res["summary"] = summarize(res["rows"])
            atomic_write_json(out / "build_curve.json", res)
            atomic_write_bytes(out / "build_curve.md", markdown_table(res).encode())
            plot_curve(res, out / "build_curve.png")
    return res
