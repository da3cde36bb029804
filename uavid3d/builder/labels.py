"""Semantic labels onto the published frames (called by the ``publish`` stage).

The ``frames`` stage converts each labelled frame's UAVid colour PNG to class indices at the
source size (``labels/<sequence>/<frame_id>.png``). Here every published frame's label goes
through the same geometry as its image, with nearest neighbour instead of interpolation (a
class between two classes does not exist):

* a source camera without distortion (a calibrated pinhole): the image was only resized, so the
  label is resized with ``cv2.INTER_NEAREST_EXACT`` (pixel-centre aligned, as the loader's
  transforms resize depth);
* a distorted source (the recipe's camera, or the self-calibrated SfM camera at the frames'
  work size): each output pixel centre goes through the frame's pinhole camera to a ray and
  through the distorted camera to a source pixel (the inverse of
  :func:`.frames.source_to_output_pixels`: the same mapping ``pycolmap.undistort_image`` and the
  resize apply to the image), and takes that pixel's class; pixels whose ray leaves the source
  image get :data:`uavid3d.store.semantic.NONE`.

Output: ``<scene>/semantic/<frame_id>.png`` (uint8 class index), and the records of the
labelled frames flagged (``FrameRecord.semantic``, the ``semantic`` column of frames.csv).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["publish_labels", "warp_task", "output_to_source_pixels"]


def output_to_source_pixels(seq_info: dict, uv_out: np.ndarray, params, distorted_camera=None) -> np.ndarray:
    """Output-frame pixels (continuous, centres at +0.5) -> source-image pixels.

    ``params``: the output frame's pinhole (fx, fy, cx, cy); ``distorted_camera``: the SfM
    camera (pycolmap, at the work size) of a self-calibrated sequence."""
    from .frames import camera_from_json

    fx, fy, cx, cy = (float(v) for v in params)
    uv = np.asarray(uv_out, dtype=np.float64).reshape(-1, 2)
    rays = np.c_[(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))]
    if seq_info["calibrated"]:
        return np.asarray(camera_from_json(seq_info["source_camera"]).img_from_cam(rays, False))
    if distorted_camera is None:
        raise ValueError("a self-calibrated sequence needs the SfM camera")
    return np.asarray(distorted_camera.img_from_cam(rays, False)) / np.asarray(seq_info["scale"])


def _undistorted_source(seq_info: dict, dist_json: dict | None) -> bool:
    from .frames import camera_from_json

    cam = camera_from_json(seq_info["source_camera"] if seq_info["calibrated"] else dist_json)
    return bool(cam.is_undistorted())


def warp_task(src: str, dst: str, seq_info: dict, dist_json: dict | None, params, out_hw) -> str:
    """One frame's class-index label (source size) onto its published frame; rewritten with
    the same bytes when run again."""
    import cv2

    from ..store import atomic_write_bytes, semantic
    from .frames import camera_from_json

    idx = semantic.decode_png(src)
    H, W = out_hw
    if _undistorted_source(seq_info, dist_json):
        out = cv2.resize(idx, (W, H), interpolation=cv2.INTER_NEAREST_EXACT)
    else:
        dist = None if seq_info["calibrated"] else camera_from_json(dist_json)
        ys, xs = np.mgrid[0:H, 0:W]
        uv = np.c_[xs.ravel() + 0.5, ys.ravel() + 0.5]
        src_uv = output_to_source_pixels(seq_info, uv, params, dist)
        ix, iy = np.floor(src_uv[:, 0]), np.floor(src_uv[:, 1])
        ok = np.isfinite(ix) & np.isfinite(iy) & (ix >= 0) & (iy >= 0) & (ix < idx.shape[1]) & (iy < idx.shape[0])
        out = np.full(H * W, semantic.NONE, np.uint8)
        out[ok] = idx[iy[ok].astype(np.int64), ix[ok].astype(np.int64)]
        out = out.reshape(H, W)
    atomic_write_bytes(dst, semantic.encode_png(np.ascontiguousarray(out)))
    return dst


def publish_labels(records: list, frames_info: dict, sfm: dict, frames_dir: Path, out: Path, executor,
                   on_done=None) -> int:  # fmt: skip
    """Write ``out/semantic/<frame_id>.png`` for the published ``records`` whose frame has a
    label and flag those records; returns how many."""
    from ..store import semantic

    by_id = {f["frame_id"]: f for f in frames_info["frames"]}
    tasks, labelled = [], []
    for r in records:
        f = by_id[r.frame_id]
        if not f.get("label"):
            continue
        iname = str(Path(f["image"]).relative_to("images"))
        dist = None
        if sfm.get("distorted_cameras"):
            dist = sfm["distorted_cameras"][str(sfm["image_camera"][iname])]
        tasks.append((str(Path(frames_dir) / f["label"]), str(Path(out) / semantic.FOLDER / f"{r.frame_id}.png"),
                      frames_info["sequences"][f["sequence"]], dist, list(r.camera.params()),
                      (r.camera.height, r.camera.width)))  # fmt: skip
        labelled.append(r)
    if tasks:
        executor.run_all(warp_task, tasks, desc="labels", on_done=on_done)
    for r in labelled:
        r.semantic = True
    return len(labelled)
