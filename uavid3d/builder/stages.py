"""The standard stages, ``frames -> sfm -> georeg -> sparse -> dense -> publish``: what each
reads from the recipe (its parameters and raw input files) and how the runner calls its
``main``. Each registers with :func:`~uavid3d.builder.pipeline.register_stage`; the modules it
runs are named by the stage module alone, whose imports are followed for the stage's key.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from ..store import write_dataset_index
from .pipeline import STAGES, Build, Stage, register_stage
from .recipe import Recipe


def _asdict(x):
    return dataclasses.asdict(x) if x is not None else None


def _frames_params(r: Recipe) -> dict:
    from .frames import confs

    return {"sequences": [_asdict(s) for s in r.sequences], "frames": _asdict(r.frames),
            "camera": _asdict(r.camera), "masks": r.masks, "conf": confs["default"]}  # fmt: skip


def _frames_inputs(r: Recipe) -> list[Path]:
    from .common import list_images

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
        ld = r.labels_dir(s)
        out += sorted(ld.glob("*.png")) if ld is not None and ld.is_dir() else []
    return out


def _frames_run(b: Build, out: Path) -> dict:
    from .frames import main

    main({}, b.recipe, out, executor=b.executor, checkpoint=b.checkpoint)
    info = json.loads((out / "frames.json").read_text())
    return {"frames": len(info["frames"]), "sequences": len(info["sequences"])}


def _sfm_conf(r: Recipe) -> dict:
    from .sfm import resolve_conf

    return resolve_conf(r.sfm.preset, dataclasses.asdict(r.sfm))


def _sfm_params(r: Recipe) -> dict:
    from .sfm_priors import uses_priors

    conf = _sfm_conf(r)
    return conf | ({"prior_flightlog": _asdict(r.georef.flightlog)} if uses_priors(r, conf) else {})


def _flightlog_files(r: Recipe) -> list[Path]:
    return [r.resolve(r.georef.flightlog.files.format(sequence=s.name)) for s in r.sequences]


def _sfm_inputs(r: Recipe) -> list[Path]:
    from .sfm_priors import uses_priors

    return _flightlog_files(r) if uses_priors(r, _sfm_conf(r)) else []


def _sfm_run(b: Build, out: Path) -> dict:
    from .frames import read_frames_json
    from .sfm import main
    from .sfm_priors import pose_priors

    conf = _sfm_conf(b.recipe)
    priors = pose_priors(b.recipe, read_frames_json(b.dir("frames")), conf)
    main(conf, b.dir("frames"), out, executor=b.executor, checkpoint=b.checkpoint, log_dir=b.logs,
         priors=priors)  # fmt: skip
    s = json.loads((out / "sfm.json").read_text())
    b.log(f"registered {s['registered']}/{s['images']} frames, {len(s['models'])} model(s), "
          f"{s['kept']['points3D']} points, reprojection error {s['kept']['mean_reprojection_error_px']:.3f} px")  # fmt: skip
    return {k: s[k] for k in ("images", "registered", "registered_fraction", "kept")} | {"models": len(s["models"])}


def _georeg_conf(r: Recipe) -> dict:
    from .georeg import PRESETS

    conf = dict(PRESETS[r.georef.preset])
    for k, v in (("icp_voxels", r.georef.icp_voxels), ("sor_neighbors", r.georef.sor_neighbors),
                 ("sor_std_ratio", r.georef.sor_std_ratio), ("gauge", r.georef.gauge)):  # fmt: skip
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
        out += _flightlog_files(r)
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


def _georeg_gate(b: Build) -> list[str]:
    """The geometry gate (georeg_qa): one line per failing sequence."""
    qa = json.loads((b.dir("georeg") / "georeg.json").read_text()).get("qa") or {}
    return [f"{seq}: {'; '.join(bad)}" for seq, bad in sorted((qa.get("failures") or {}).items())]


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


def _stage(name: str, deps: tuple[str, ...], params, run, raw_inputs=lambda r: [], **kw) -> None:
    register_stage(Stage(name, deps, (f"uavid3d.builder.{name}",), params, run, raw_inputs, **kw))


_stage("frames", (), _frames_params, _frames_run, _frames_inputs)
# database.db: SQLite pages written by several threads (see Stage.volatile)
_stage("sfm", ("frames",), _sfm_params, _sfm_run, _sfm_inputs, volatile=("database.db",))
_stage("georeg", ("frames", "sfm"), _georeg_params, _georeg_run, _georeg_inputs, gate=_georeg_gate)
_stage("sparse", ("frames", "georeg"), lambda r: dataclasses.asdict(r.sparse), _sparse_run)
_stage("dense", ("frames", "sfm", "georeg"), _dense_params, _dense_run, _dense_inputs)
_stage("publish", ("frames", "sfm", "georeg", "sparse"), _publish_params, _publish_run, final_dir=_publish_dir,
       post_commit=_publish_index, optional_deps=("dense",))  # fmt: skip
