"""Stage ``dense``: multi-view stereo for the frames the recipe marks dense (paper: dense labels
C), run by :func:`uavid3d.mvs.stage.main` on the georeferenced model.

The stage only adapts the builder's folders to what the MVS stage reads:

* an undistorted COLMAP workspace (``.workspace/images`` links the model's images, which the
  ``sfm`` stage already undistorted to PINHOLE at the output size; ``.workspace/sparse`` is the
  ``georeg`` model, in the scene's metric world frame), hidden so that the stage record does not
  hash the images twice;
* the frames of kind ``dense`` that are registered (all posed frames serve as source views);
* the recipe's horizon masks (the ``frames`` stage resized them), the LiDAR of the recipe with
  the scene's global shift (and the LiDAR's height offset) for the roof check.

The back-end is the recipe's ``dense.preset`` (``auto``: COLMAP PatchMatch where pycolmap has
CUDA, else the CPU plane sweep); it is resolved before the stage key is made, so a build on a
CUDA machine does not reuse a CPU result or the other way round.

Outputs (see :mod:`uavid3d.mvs.stage`): ``depth/<sequence>/<frame_id>.npy`` (float32 z-depth, 0
= none), ``dense_cloud.ply``, ``qa.json`` (back-end, per-frame label coverage, LiDAR roof
check), ``dense.json``, ``mvs/`` (the MVS workspace's model, configs and masks; its image
link and COLMAP's depth and normal maps are kept only with ``dense.keep_intermediate``). ``publish`` takes the depth maps for the dense frames.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

__all__ = ["dense_conf", "dense_frames", "main"]


def dense_conf(recipe) -> dict | None:
    """The full MVS conf the recipe asks for, back-end resolved; None for ``preset: none``."""
    from ..mvs.stage import CONFS, resolve_conf

    d = recipe.dense
    if d.preset == "none":
        return None
    conf = copy.deepcopy(CONFS[d.preset])
    if d.num_sources is not None:
        conf["views"]["num_sources"] = int(d.num_sources)
    for k in ("fusion_upsample", "num_threads"):
        if getattr(d, k) is not None:
            conf[k] = int(getattr(d, k))
    conf["keep_intermediate"] = bool(d.keep_intermediate)
    return resolve_conf(conf)


def dense_frames(frames_info: dict, registered: set[str]) -> list[str]:
    """Image names (as in the model) of the registered frames of kind dense, in frame order."""
    out = []
    for f in frames_info["frames"]:
        name = str(Path(f["image"]).relative_to("images"))
        if f["kind"] == "dense" and name in registered:
            out.append(name)
    return out


def _workspace(ws: Path, model_dir: Path, image_dir: Path) -> Path:
    (ws / "sparse").mkdir(parents=True, exist_ok=True)
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        shutil.copyfile(model_dir / name, ws / "sparse" / name)
    link = ws / "images"
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(Path(image_dir).resolve(), target_is_directory=True)
    return ws


def _lidar(recipe, geo: dict) -> tuple[list[Path], list[float]]:
    """The recipe's LiDAR files for the roof check and the shift to subtract from them."""
    shift = geo["global_shift"]
    lid = recipe.georef.lidar
    if lid is None or recipe.georef.preset == "none":
        return [], shift
    # read_lidar_points subtracts the shift; the LiDAR's height offset is added like georeg does.
    return recipe.resolve_glob(lid.files), [shift[0], shift[1], shift[2] - float(lid.height_offset_m or 0.0)]


def _run_mvs(conf: dict, ws: Path, out: Path, names: list[str], lidar, shift, masks, log: Path, checkpoint,
             lidar_crs=None) -> None:  # fmt: skip
    """:func:`uavid3d.mvs.stage.main` with COLMAP's output in ``log`` and a progress bar."""
    from tqdm.auto import tqdm

    from ..mvs.stage import main as mvs_main
    from .common import native_log

    with native_log(log) as err, tqdm(total=len(names), desc="dense MVS", unit="frame", leave=False,
                                      disable=None, dynamic_ncols=True, file=err) as bar:  # fmt: skip

        def tick():
            bar.update(1)
            if checkpoint is not None:
                checkpoint()

        mvs_main(conf, ws, out, frames=names, lidar=lidar, lidar_shift=shift, lidar_crs=lidar_crs, masks=masks,
                 checkpoint=tick)  # fmt: skip


def _drop_intermediate(out: Path, ws: Path) -> None:
    # COLMAP's per-frame depth and normal maps (~10 MB a frame at 512x1024) are only
    # needed while the stage runs (and to resume it).
    for sub in ("depth_maps", "normal_maps", "consistency_graphs"):
        shutil.rmtree(out / "mvs" / "stereo" / sub, ignore_errors=True)
    # Links to the images with absolute paths: stale once the work folder moves.
    for link in (out / "mvs" / "images", ws / "images"):
        if link.is_symlink():
            link.unlink()


def _summary(out: Path, say) -> dict:
    qa = json.loads((out / "qa.json").read_text())
    roof = (qa.get("lidar_roof_check") or {}).get("point_to_surface")
    if roof and roof.get("median") is not None:
        say(f"LiDAR roof check: median {roof['median']:.3f} m, mean {roof['mean']:.3f} m, "
            f"p80 {roof['p80']:.3f} m")  # fmt: skip
    say(f"labels on {qa['mean_labelled']:.1%} of the pixels on average, "
        f"{qa['times_s']['mvs_per_frame']:.1f} s per frame MVS")  # fmt: skip
    return {"backend": qa["backend"], "frames": qa["n_frames"], "mean_labelled": qa["mean_labelled"],
            "cloud_points": qa["n_cloud_points"], "lidar_roof_check": roof}  # fmt: skip


def main(recipe, frames_dir: Path, sfm_dir: Path, georeg_dir: Path, out: Path, *, checkpoint=None,
         progress=None, log_dir: Path | None = None) -> dict:  # fmt: skip
    """Run MVS for the dense frames of ``recipe`` into ``out``; returns a summary (back-end,
    frames, coverage, roof check). COLMAP's own log (fusion, PatchMatch) goes to
    ``log_dir/colmap.log``."""
    import pycolmap

    from .frames import read_frames_json

    out = Path(out)
    say = progress or (lambda msg: None)
    conf = dense_conf(recipe)
    if conf is None:
        say("dense.preset is none: every frame keeps its sparse label")
        return {"backend": None, "frames": 0}
    frames_info = read_frames_json(frames_dir)
    sfm = json.loads((Path(sfm_dir) / "sfm.json").read_text())
    geo = json.loads((Path(georeg_dir) / "georeg.json").read_text())
    rec = pycolmap.Reconstruction(str(Path(georeg_dir) / "model"))
    registered = {rec.images[i].name for i in rec.reg_image_ids()}
    names = dense_frames(frames_info, registered)
    if not names:
        say("no registered frame of kind dense: nothing to do")
        return {"backend": conf["backend"], "frames": 0}
    image_dir = Path(sfm_dir if sfm["image_dir"] == "sfm" else frames_dir) / "images"
    ws = _workspace(out / ".workspace", Path(georeg_dir) / "model", image_dir)
    lidar, shift = _lidar(recipe, geo)
    masks = Path(frames_dir) / "masks"  # the recipe's masks as the frames stage resized them
    masks = masks if masks.is_dir() else None
    say(f"back-end {conf['backend']} on {len(names)} dense frames ({len(registered)} posed views)")
    # The roof check reads the LiDAR in the scene's CRS, reprojected like the georeg stage does.
    lid = recipe.georef.lidar
    crs = (recipe.location.crs, lid.crs) if lid is not None else None
    _run_mvs(conf, ws, out, names, lidar, shift, masks, Path(log_dir or out) / "colmap.log", checkpoint, crs)
    if not conf["keep_intermediate"]:
        _drop_intermediate(out, ws)
    return _summary(out, say)
