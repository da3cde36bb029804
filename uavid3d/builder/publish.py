"""Stage ``publish``: the scene in the canonical layout of :mod:`uavid3d.store`, plus the
COLMAP model and a QA report.

Written into a staging folder that the pipeline moves into ``WORKDIR/dataset/<scene>`` only
when everything (MANIFEST last) is in place, so a published scene is never partial:

* ``rgb/``, ``depth/`` (uint16 PNG, metres x ``depth_scale``), ``frames.csv``, ``scene.json``;
* ``semantic/``: the class-index labels of the frames that have one (:mod:`.labels`);
* ``colmap/{cameras,images,points3D}.bin``: the georeferenced model (world frame);
* ``qa/report.json``: registered frames, reprojection error, georeferencing residuals (ICP
  levels, SfM->LiDAR distances, GCPs), the dense stage's back-end and LiDAR roof check (mean,
  median, 80th percentile), per-frame coverage, AGL and min/median/max depth, and
  histograms of those (the paper's Fig. 3b); ``qa/histograms.png`` plots them.

Everything here is a function of the stage inputs only (no times, no absolute paths), so two
builds of the same inputs publish byte-identical scenes, whichever executor ran them. Frames
whose depth label comes from the ``dense`` stage (:mod:`.dense`) are taken from
``dense_dir/depth/<frame_id>.npy`` when given; all others carry the sparse label.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import PROTOCOL_VERSION, __version__
from ..store import SceneMeta, SceneWriter, atomic_write_bytes, encode_depth_png

__all__ = ["confs", "main", "publish_frame_task", "histograms"]

confs = {"default": {"depth_format": "png16", "depth_scale": 64.0}}
HIST_BINS = {
    # Sparse maps cover a few % of a frame, dense ones most of it: fine bins low, coarse high.
    "coverage": np.r_[np.arange(0, 0.2, 0.01), np.arange(0.2, 1.0001, 0.1)],
    "agl_m": np.arange(0, 205, 5.0),
    "min_m": np.arange(0, 310, 10.0),
    "median_m": np.arange(0, 310, 10.0),
    "max99_m": np.arange(0, 510, 10.0),
}


def publish_frame_task(rgb_src: str, depth_src: str, scene_dir: str, frame_id: str, depth_format: str,
                       depth_scale: float) -> dict:  # fmt: skip
    """Copy one frame's RGB (already an 8-bit PNG) and encode its depth into the scene;
    returns the coverage and depth figures of the published label."""
    from .sparse import depth_stats

    d = Path(scene_dir)
    with open(rgb_src, "rb") as f:
        atomic_write_bytes(d / "rgb" / f"{frame_id}.png", f.read())
    depth = np.load(depth_src, allow_pickle=False)
    if depth_format == "npy":
        shutil.copyfile(depth_src, d / "depth" / f".{frame_id}.tmp")
        (d / "depth" / f".{frame_id}.tmp").replace(d / "depth" / f"{frame_id}.npy")
    else:
        atomic_write_bytes(d / "depth" / f"{frame_id}.png", encode_depth_png(depth, depth_scale))
    return depth_stats(depth)


def histograms(rows: list[dict]) -> dict:
    """Counts per bin of the Fig. 3b quantities over the frames (None values left out)."""
    out = {}
    for key, bins in HIST_BINS.items():
        v = np.array([r[key] for r in rows if r.get(key) is not None], dtype=np.float64)
        counts, _ = np.histogram(np.clip(v, bins[0], bins[-1]), bins=bins)
        out[key] = {"bins": [float(b) for b in bins], "counts": [int(c) for c in counts], "n": int(v.size)}
    return out


def _plot(hist: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    labels = {"coverage": "coverage (fraction of pixels)", "agl_m": "AGL (m)", "min_m": "min depth (m)",
              "median_m": "median depth (m)", "max99_m": "max depth, top 1 % dropped (m)"}  # fmt: skip
    fig, axes = plt.subplots(1, len(hist), figsize=(4 * len(hist), 3.2), dpi=80)
    for ax, (k, h) in zip(axes, hist.items(), strict=True):
        b = np.array(h["bins"])
        ax.bar(b[:-1], h["counts"], width=np.diff(b), align="edge", color="#3b75af", edgecolor="white")
        ax.set_xlabel(labels[k])
        ax.set_ylabel("frames")
    fig.suptitle(title)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    # No metadata: the PNG bytes then depend on the plot only.
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _sources(recipe) -> dict:
    """The scene's inputs as the recipe names them (relative): no absolute paths in published
    files."""
    g = recipe.georef
    return {
        "sequences": {s.name: s.images or s.video for s in recipe.sequences},
        "lidar": None if g.lidar is None else {"files": g.lidar.files, "vertical_datum": g.lidar.vertical_datum or recipe.location.vertical_datum, "classes": g.lidar.classes},
        "gcp": None if g.gcp is None else {"file": g.gcp.file},
        "flightlog": None if g.flightlog is None else {"files": g.flightlog.files, "crs": g.flightlog.crs},
        "gdem": None if recipe.gdem is None else {"files": recipe.gdem.files, "vertical_datum": recipe.gdem.vertical_datum},
        "recipe": recipe.path.name if recipe.path else None,
        "builder": f"uavid3d {__version__}",
    }  # fmt: skip


def _scene_meta(recipe, conf: dict, geo: dict, size, sources: dict) -> SceneMeta:
    return SceneMeta(
        scene_id=recipe.scene, crs=recipe.location.crs, global_shift=tuple(geo["global_shift"]),
        vertical_datum=recipe.location.vertical_datum, depth_range=tuple(recipe.depth_range),
        image_size=tuple(size), depth_format=conf["depth_format"], depth_scale=float(conf["depth_scale"]),
        sources=sources,
        extra={"protocol_version": PROTOCOL_VERSION, "sim3": geo.get("sim3")},
    )  # fmt: skip


def _depth_source(f: dict, iname: str, sparse_dir: Path, dense_dir: Path | None) -> tuple[Path, str]:
    """(depth file, kind) of a frame: the dense label where the frame is dense and the dense
    stage made one, else the sparse label."""
    if dense_dir is not None and f["kind"] == "dense":
        # depth/<frame_id>.npy, or depth/<image name without extension>.npy (the MVS
        # workspace's naming: depth/<sequence>/<frame_id>.npy)
        for cand in (Path(dense_dir) / "depth" / f"{f['frame_id']}.npy",
                     Path(dense_dir) / "depth" / Path(iname).with_suffix(".npy")):  # fmt: skip
            if cand.exists():
                return cand, "dense"
    return Path(sparse_dir) / "depth" / f"{f['frame_id']}.npy", "sparse"


@dataclass
class _Frames:
    """The published frames: their records, copy tasks and QA rows; the unregistered ones."""

    records: list = field(default_factory=list)
    tasks: list = field(default_factory=list)
    rows: list = field(default_factory=list)
    missing: list = field(default_factory=list)
    dense_requested: int = 0


def _plan_frames(frames_info: dict, rec, geo: dict, img_root: Path, sparse_dir: Path, dense_dir, out: Path,
                 conf: dict) -> _Frames:  # fmt: skip
    from ..camera import from_pycolmap, pose_from_pycolmap
    from ..store import FrameRecord

    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    plan = _Frames()
    for f in frames_info["frames"]:
        iname = str(Path(f["image"]).relative_to("images"))
        im = by_name.get(iname)
        if im is None:
            plan.missing.append(f["frame_id"])
            continue
        plan.dense_requested += f["kind"] == "dense"
        dpath, kind = _depth_source(f, iname, sparse_dir, dense_dir)
        agl = (geo.get("agl_m") or {}).get(iname)
        quality = (geo.get("frame_quality") or {}).get(iname) or {}
        plan.records.append(FrameRecord(f["frame_id"], f["sequence"], f["index"], kind,
                                        from_pycolmap(rec.cameras[im.camera_id]), pose_from_pycolmap(im.cam_from_world()),
                                        float("nan") if agl is None else float(agl), quality=quality))  # fmt: skip
        plan.tasks.append((str(img_root / iname), str(dpath), str(out), f["frame_id"], conf["depth_format"],
                           float(conf["depth_scale"])))  # fmt: skip
        plan.rows.append({"frame_id": f["frame_id"], "kind": kind, "agl_m": agl})
    return plan


def geometry_qa_entry(qa: dict) -> dict:
    """``scene.json``'s ``geometry_qa``: the gate's verdict, bounds and figures per sequence. A
    published scene that failed was published with ``--accept-qa`` (``accepted``)."""
    keep = ("frames", "frames_total", "lidar_offset_max_m", "lidar_abs_median_m", "gcps", "gcp_rmse_m", "flightlog_max_dxy_m",
            "flightlog_max_dz_m")  # fmt: skip
    return {"passed": bool(qa["passed"]), "accepted_despite_failure": not qa["passed"],
            "failures": qa.get("failures") or {}, "thresholds": qa["thresholds"],
            "repairs": {k: v.get("action") for k, v in (qa.get("repairs") or {}).items()},
            "sequences": {k: {f: v.get(f) for f in keep} for k, v in qa["sequences"].items()}}  # fmt: skip


def _dense_qa(dense_dir: Path | None) -> dict | None:
    if dense_dir is None or not (Path(dense_dir) / "qa.json").is_file():
        return None
    q = json.loads((Path(dense_dir) / "qa.json").read_text())
    # Figures only, no timings: the published scene is a function of the inputs (per-frame
    # coverage is in per_frame, from the published labels).
    return {"backend": q["backend"], "frames": q["n_frames"], "fused_points": q["n_fused_points"],
            "cloud_points": q["n_cloud_points"], "mean_labelled": q["mean_labelled"],
            "lidar_roof_check": q.get("lidar_roof_check")}  # fmt: skip


def _labels(records: list, dense_qa: dict | None) -> dict:
    n_dense = sum(r.kind == "dense" for r in records)
    labels = {"dense": n_dense, "sparse": len(records) - n_dense,
              "sparse_from": "SfM points, occlusion-aware projection"}  # fmt: skip
    if dense_qa is not None:
        labels["dense_from"] = (f"multi-view stereo ({dense_qa['backend']}), fused and cleaned "
                                "cloud, occlusion-aware projection")  # fmt: skip
    return labels


def _add_gdem(writer: SceneWriter, recipe, sources: dict) -> None:
    """The DEM travels with the scene (in the manifest), so TanDepth finds it wherever the
    dataset is copied; sources name it relative to the scene folder."""
    if recipe.gdem is None:
        return
    names = []
    for dem in recipe.resolve_glob(recipe.gdem.files):
        data = dem.read_bytes()
        if dem.suffix.lower() == ".vrt":  # its tiles travel too, next to it
            data, tiles = vrt_with_local_tiles(dem)
            for name, tile in tiles:
                writer.add_file(f"gdem/{name}", tile.read_bytes())
        writer.add_file(f"gdem/{dem.name}", data)
        names.append(f"gdem/{dem.name}")
    sources["gdem"] = {"files": names, "vertical_datum": recipe.gdem.vertical_datum,
                       "vertical_offset_m": recipe.gdem.vertical_offset_m}  # fmt: skip


def vrt_with_local_tiles(vrt: Path) -> tuple[bytes, list[tuple[str, Path]]]:
    """A GDAL VRT rewritten to name its tiles by file name next to it (``relativeToVRT="1"``),
    and the (name, path) of each tile to copy there: the scene's ``gdem/`` then opens
    wherever the dataset is copied. Tiles sharing a file name get a numbered prefix."""
    import xml.etree.ElementTree as ET

    from ..errors import InputError

    try:
        root = ET.fromstring(vrt.read_bytes())
    except ET.ParseError as e:
        raise InputError(f"{vrt}: not a GDAL VRT ({e})") from None
    tiles: dict[Path, str] = {}
    for el in root.iter("SourceFilename"):
        src = Path((el.text or "").strip())
        src = vrt.parent / src if el.get("relativeToVRT") == "1" else src
        if not src.is_file():
            raise InputError(f"{vrt}: its tile {src} does not exist")
        name = tiles.get(src.resolve())
        if name is None:
            taken = set(tiles.values()) | {vrt.name}
            name = src.name if src.name not in taken else f"{len(tiles):03d}_{src.name}"
            tiles[src.resolve()] = name
        el.text, el.attrib["relativeToVRT"] = name, "1"
    return ET.tostring(root), [(n, p) for p, n in tiles.items()]


def _report(recipe, frames_info: dict, plan: _Frames, sfm: dict, geo: dict, sparse: dict, dense_qa, hist) -> dict:
    n, rows = len(frames_info["frames"]), plan.rows
    return {
        "scene": recipe.scene,
        "frames": {"total": n, "registered": n - len(plan.missing), "registered_fraction": (n - len(plan.missing)) / max(1, n),
                   "unregistered": plan.missing, "dense_requested": plan.dense_requested,
                   "dense_labelled": sum(r["kind"] == "dense" for r in rows)},
        "sfm": {"kept": sfm["kept"], "models": sfm["models"], "preset": sfm["conf"]},
        "georef": {k: geo.get(k) for k in ("init", "icp", "residuals", "sor", "sim3", "warnings")},
        "sparse": {"points": sparse["points"], "filters": sparse["conf"]},
        "dense": dense_qa,
        "per_frame": rows,
        "histograms": hist,
    }  # fmt: skip


def main(conf: dict, recipe, frames_dir: Path, sfm_dir: Path, georeg_dir: Path, sparse_dir: Path,
         out: Path, overwrite: bool = False, *, dense_dir: Path | None = None, executor=None,
         checkpoint=None) -> Path:  # fmt: skip
    """Write the scene into ``out`` (the scene folder itself); returns ``out/MANIFEST.json``."""
    import pycolmap

    from .executor import LocalExecutor
    from .frames import read_frames_json
    from .labels import publish_labels
    from .sparse import read_sparse_json

    conf = {**confs["default"], **(conf or {})}
    out = Path(out)
    if (out / "MANIFEST.json").exists() and not overwrite:
        return out / "MANIFEST.json"
    executor = executor or LocalExecutor()
    frames_info = read_frames_json(frames_dir)
    sfm = json.loads((Path(sfm_dir) / "sfm.json").read_text())
    geo = json.loads((Path(georeg_dir) / "georeg.json").read_text())
    sparse = read_sparse_json(sparse_dir)
    rec = pycolmap.Reconstruction(str(Path(georeg_dir) / "model"))
    img_root = Path(sfm_dir if sfm["image_dir"] == "sfm" else frames_dir) / "images"
    sources = _sources(recipe)
    meta = _scene_meta(recipe, conf, geo, frames_info["size"], sources)
    writer = SceneWriter(out.parent, meta)  # staged beside the scene folder, renamed by the runner
    if writer.dir != out:
        raise ValueError(f"publish: output folder must be named after the scene ({recipe.scene})")
    plan = _plan_frames(frames_info, rec, geo, img_root, sparse_dir, dense_dir, out, conf)
    dense_qa = _dense_qa(dense_dir)
    meta.extra["labels"] = _labels(plan.records, dense_qa)
    if geo.get("qa"):
        meta.extra["geometry_qa"] = geometry_qa_entry(geo["qa"])
    done = (lambda i, r: checkpoint()) if checkpoint else None
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    for row, st in zip(plan.rows, executor.run_all(publish_frame_task, plan.tasks, desc="publish", on_done=done),
                       strict=True):  # fmt: skip
        row.update(st)
    publish_labels(plan.records, frames_info, sfm, frames_dir, out, executor, done)
    for r in plan.records:
        writer.add_frame(r, None, None)
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        writer.add_file(f"colmap/{name}", (Path(georeg_dir) / "model" / name).read_bytes())
    _add_gdem(writer, recipe, sources)
    hist = histograms(plan.rows)
    report = _report(recipe, frames_info, plan, sfm, geo, sparse, dense_qa, hist)
    writer.add_file("qa/report.json", (json.dumps(report, indent=2, sort_keys=True) + "\n").encode())
    _plot(hist, out / "qa" / "histograms.png", f"{recipe.scene}: {len(plan.rows)} frames")
    return writer.close()
