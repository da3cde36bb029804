"""Stage ``frames``: source sequences (image folders or videos) -> sampled, undistorted,
resized frames.

For every sequence of the recipe the stage picks the sampled source frames (``sample_fps`` of
a ``source_fps`` source, or every ``step``-th, within ``start:stop``), marks each as ``dense``
or ``sparse``, and writes one PNG per frame under ``OUT/images/<sequence>/<frame_id>.png``.

Two paths, depending on whether the recipe knows the camera:

* **calibrated** (``camera:`` given): each frame is undistorted with pycolmap
  (``undistort_image``) and resized to ``frames.size`` (default 512x1024, H x W) with K updated
  (:meth:`uavid3d.camera.Camera.resize`); SfM then runs with this fixed PINHOLE camera.
* **self-calibrating** (no ``camera:``): frames are only resized, keeping the aspect ratio
  (width = ``frames.size`` W), so that SfM can estimate a square-pixel distortion model; the
  ``sfm`` stage undistorts and resizes to ``frames.size`` afterwards.

Semantic labels (a sequence's UAVid colour PNGs, :meth:`.recipe.Recipe.labels_dir`) are matched
to frames by file name and written as class indices at the source size,
``OUT/labels/<sequence>/<frame_id>.png`` (the frame's ``label`` in ``frames.json``; frames without
a label file have none); the ``publish`` stage warps them onto the published frames
(:mod:`.labels`).

``OUT/frames.json`` lists the frames (id, sequence, source index, time, kind, source file) and
per sequence how source pixels map to the frames (source camera or scale), which the
georeferencing stage needs for GCP observations.

Memory: images are read one per task; a video is streamed in one task per sequence: every
frame is ``grab``-bed (decoded: inter-coded frames need their predecessors; no seeking, which
OpenCV does not do exactly for every codec), only the sampled ones are ``retrieve``-d into one
reused buffer, resized and written before the next, so a 4K video costs one frame of memory.
Their timings and peak memory go to the log and to the hidden ``OUT/.video_timings.json``, which
the stage's record does not hash (:func:`uavid3d.records.output_files`): outputs stay
byte-identical between runs.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import re
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..camera import Camera
from ..store import FrameRecord, atomic_write_bytes, atomic_write_json
from .common import RecipeError, image_size, list_images

if TYPE_CHECKING:  # type hints only: the stage does not run the recipe parser
    from .recipe import Recipe

__all__ = ["confs", "main", "plan_frames", "read_frames_json", "CAMERA_MODEL_PARAMS", "TIMINGS_FILE"]

log = logging.getLogger(__name__)
TIMINGS_FILE = ".video_timings.json"  # hidden: not an output (see the module docstring)

confs = {
    # The dataset's default: the paper's 512x1024 assets.
    "default": {"interpolation": "area", "png_compression": 3},
}


class _ModelParams(dict):
    """Number of parameters per COLMAP camera model, filled from pycolmap on first use."""

    def _fill(self):
        if not dict.__len__(self):
            import pycolmap

            for name in (n for n in pycolmap.CameraModelId.__members__ if n != "INVALID"):
                with contextlib.suppress(Exception):  # models pycolmap cannot create (none today)
                    self[name] = len(pycolmap.Camera.create_from_model_name(0, name, 1.0, 10, 10).params)

    def __contains__(self, k):
        self._fill()
        return dict.__contains__(self, k)

    def __getitem__(self, k):
        self._fill()
        return dict.__getitem__(self, k)

    def __iter__(self):
        self._fill()
        return dict.__iter__(self)


CAMERA_MODEL_PARAMS = _ModelParams()
_INTERP = {"area": 3, "linear": 1, "cubic": 2, "lanczos": 4}  # cv2.INTER_* values


# -- planning --------------------------------------------------------------------------------
def _source_frames(recipe: Recipe, seq) -> tuple[list[int], list[str] | None, float | None, tuple[int, int]]:
    """(source indices, image files or None for a video, source fps, (width, height))."""
    if seq.images is not None:
        folder = recipe.resolve(seq.images)
        if not folder.is_dir():
            raise RecipeError(f"{folder}: sequence folder not found ({recipe.name}: sequence {seq.name})")
        files = list_images(folder)
        if not files:
            raise RecipeError(f"{folder}: no images in the sequence folder ({recipe.name})")
        # Numbered frames (000123.png) keep their number as the frame index, so ids match the
        # video frame numbers of UAVid; other names get their position.
        nums = [re.fullmatch(r"\D*(\d+)", f.stem) for f in files]
        if all(nums) and len({int(m.group(1)) for m in nums}) == len(files):
            idx = [int(m.group(1)) for m in nums]
        else:
            idx = list(range(len(files)))
        order = np.argsort(idx, kind="stable")
        files = [files[i] for i in order]
        idx = [idx[i] for i in order]
        return idx, [str(f) for f in files], recipe.seq_value(seq, "source_fps"), image_size(files[0])
    import cv2

    path = recipe.resolve(seq.video)
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise RecipeError(f"{path}: OpenCV cannot open this video ({recipe.name}: sequence {seq.name})")
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    fps = recipe.seq_value(seq, "source_fps") or float(cap.get(cv2.CAP_PROP_FPS)) or None
    size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    cap.release()
    if n <= 0:
        raise RecipeError(f"{path}: the video reports no frames")
    return list(range(n)), None, fps, size


def plan_frames(recipe: Recipe) -> list[dict]:
    """The sampled frames of every sequence: dicts with ``frame_id, sequence, index, kind,
    time_s, source`` (source path relative to the inputs, ``#N`` for a video frame)."""
    out = []
    for seq in recipe.sequences:
        idx, files, fps, _ = _source_frames(recipe, seq)
        step = recipe.seq_value(seq, "step")
        sfps = recipe.seq_value(seq, "sample_fps")
        if step is None and sfps is not None and fps is None:
            raise RecipeError(f"{recipe.name}: sequence {seq.name}: sample_fps needs source_fps")
        picks = [k for k, i in enumerate(idx) if i >= seq.start and (seq.stop is None or i < seq.stop)]
        if step is not None:  # every step-th source frame (by frame number for image folders)
            base = idx[picks[0]] if picks else 0
            picks = [k for k in picks if (idx[k] - base) % step == 0]
        elif sfps is not None and picks:
            # On the clock: the frame nearest to every 1/sample_fps tick. A folder of every frame
            # and one of every 100th (UAVid's labelled Images/) both give sensible samples.
            t = np.array([idx[k] for k in picks], dtype=np.float64) / fps
            ticks = np.arange(t[0], t[-1] + 0.5 / fps, 1.0 / sfps)
            near = np.clip(np.searchsorted(t, ticks), 1, len(t) - 1)
            near -= (ticks - t[near - 1]) < (t[near] - ticks)
            picks = [picks[j] for j in np.unique(np.clip(near, 0, len(t) - 1))]
        mf = recipe.frames.max_frames
        if mf is not None and len(picks) > mf:
            picks = [picks[int(round(j))] for j in np.linspace(0, len(picks) - 1, mf)]
        kind = recipe.seq_value(seq, "kind")
        every = recipe.seq_value(seq, "dense_every")
        rel = seq.images if files is not None else seq.video
        for n, k in enumerate(picks):
            i = idx[k]
            src = (str(Path(rel) / Path(files[k]).name) if files is not None else f"{rel}#{i}")
            out.append({
                "frame_id": FrameRecord.make_id(seq.name, i),
                "sequence": seq.name,
                "index": int(i),
                "kind": ("dense" if n % every == 0 else "sparse") if every else kind,
                "time_s": (i / fps) if fps else None,
                "source": src,
                "image": f"images/{seq.name}/{FrameRecord.make_id(seq.name, i)}.png",
            })  # fmt: skip
    return out


# -- camera handling -------------------------------------------------------------------------
def _source_camera(recipe: Recipe, width: int, height: int):
    """The recipe's camera as a pycolmap.Camera at the source size (or None)."""
    spec = recipe.camera
    if spec is None:
        return None
    import pycolmap

    cam = pycolmap.Camera(model=spec.model, width=width, height=height, params=list(spec.params))
    if spec.size is not None and tuple(spec.size) != (height, width):
        h0, w0 = spec.size
        if abs(w0 / h0 - width / height) > 1e-3:
            raise RecipeError(
                f"{recipe.name}: camera.size {h0}x{w0} (HxW) has another aspect ratio than the "
                f"source frames {height}x{width}"
            )
        cam = pycolmap.Camera(model=spec.model, width=w0, height=h0, params=list(spec.params))
        cam.rescale(width, height)
    return cam


def _camera_json(cam) -> dict:
    return {"model": cam.model.name, "width": int(cam.width), "height": int(cam.height),
            "params": [float(p) for p in cam.params]}  # fmt: skip


def camera_from_json(d: dict):
    import pycolmap

    return pycolmap.Camera(model=d["model"], width=d["width"], height=d["height"], params=d["params"])


@functools.lru_cache(maxsize=8)
def _undistorter(cam_json: str):
    """(undistort options, distorted camera, undistorted camera) for a camera; cached per task
    process, since every frame of a sequence shares it."""
    import pycolmap

    cam = camera_from_json(json.loads(cam_json))
    opts = pycolmap.UndistortCameraOptions()
    return opts, cam, pycolmap.undistort_camera(opts, cam)


def _process(rgb: np.ndarray, cam_json: str | None, out_hw, interp: str) -> np.ndarray:
    """Undistort (when a distorted camera is given) and resize one RGB (or BGR) frame."""
    import cv2

    if cam_json is not None:
        import pycolmap

        opts, cam, _ = _undistorter(cam_json)
        if not cam.is_undistorted():
            bmp, _ = pycolmap.undistort_image(opts, pycolmap.Bitmap.from_array(rgb), cam)
            rgb = bmp.to_array()
    h, w = out_hw
    if rgb.shape[:2] != (h, w):
        rgb = cv2.resize(rgb, (w, h), interpolation=_INTERP[interp])
    return np.ascontiguousarray(rgb)


def _write_png(path: Path, rgb: np.ndarray, compression: int, *, bgr: bool = False) -> None:
    """``rgb`` as a PNG (``bgr``: the array is already in OpenCV's channel order)."""
    import cv2

    ok, buf = cv2.imencode(".png", rgb if bgr else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_PNG_COMPRESSION, compression])  # fmt: skip
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def _read_rgb(path: str, expect_wh) -> np.ndarray:
    import cv2

    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise RecipeError(f"{path}: not a readable image")
    if (img.shape[1], img.shape[0]) != tuple(expect_wh):
        raise RecipeError(
            f"{path}: image is {img.shape[1]}x{img.shape[0]}, the sequence's first image is "
            f"{expect_wh[0]}x{expect_wh[1]}; a sequence needs one image size"
        )
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# -- tasks (module level: they run on process-pool and Dask workers) -------------------------
def image_task(src: str, dst: str, expect_wh, cam_json, out_hw, interp, compression) -> str:
    """One frame of an image folder. Idempotent: an existing output (written atomically, so
    complete) is kept."""
    dst_p = Path(dst)
    if not dst_p.exists():
        _write_png(dst_p, _process(_read_rgb(src, expect_wh), cam_json, out_hw, interp), compression)
    return dst


def video_task(src: str, indices: list[int], dsts: list[str], cam_json, out_hw, interp, compression) -> dict:
    """The sampled frames of one video, streamed (every frame grabbed in order, the sampled ones
    retrieved, resized, written). Returns timings: seconds of ``grab`` (all frames), ``retrieve``,
    ``process`` (undistort + resize) and ``write``, the task process's peak memory, and per
    written frame id its decode ms (grab + retrieve)."""
    import cv2

    todo = {i: d for i, d in zip(indices, dsts, strict=True) if not Path(d).exists()}
    st = {"grab_s": 0.0, "retrieve_s": 0.0, "process_s": 0.0, "write_s": 0.0, "frames": {}, "peak_rss_mb": None}
    clock, last, i, buf = time.perf_counter, max(todo, default=-1), 0, None
    t_start, cap = clock(), cv2.VideoCapture(src) if todo else None
    try:
        while i <= last:
            t0 = clock()
            if not cap.grab():
                raise RecipeError(f"{src}: video ended at frame {i}, before frame {last}")
            t1 = clock()
            if i in todo:
                ok, buf = cap.retrieve(buf)
                if not ok:
                    raise RecipeError(f"{src}: cannot decode frame {i}")
                t2 = clock()
                # Undistortion and resizing work per channel: the frame stays in OpenCV's BGR
                # order (the same bytes as through RGB, two 4K colour conversions fewer).
                img = _process(buf, cam_json, out_hw, interp)
                t3 = clock()
                _write_png(Path(todo[i]), img, compression, bgr=True)
                for k, dt in (("retrieve_s", t2 - t1), ("process_s", t3 - t2), ("write_s", clock() - t3)):
                    st[k] += dt
                st["frames"][Path(todo[i]).stem] = round((t2 - t0) * 1e3, 3)
            st["grab_s"] += t1 - t0
            i += 1
    finally:
        if cap is not None:
            cap.release()
    with contextlib.suppress(OSError), open("/proc/self/status") as f:  # Linux: VmHWM, in kB
        st["peak_rss_mb"] = next((int(ln.split()[1]) / 1024 for ln in f if ln.startswith("VmHWM:")), None)
    return {**st, "decoded": i, "written": len(st["frames"]), "wall_s": clock() - t_start}


def label_task(src: str, dst: str, expect_wh) -> str:
    """A UAVid colour label -> class-index PNG (:mod:`uavid3d.store.semantic`) at the source
    size; a colour outside UAVid's palette or another size than the frames is an error."""
    from ..store import StoreError, semantic

    dst_p = Path(dst)
    if not dst_p.exists():
        try:
            idx = semantic.read_colors(src)
        except StoreError as e:
            raise RecipeError(str(e)) from None
        if (idx.shape[1], idx.shape[0]) != tuple(expect_wh):
            raise RecipeError(f"{src}: label image is {idx.shape[1]}x{idx.shape[0]}, the sequence's frames "
                              f"are {expect_wh[0]}x{expect_wh[1]}")  # fmt: skip
        atomic_write_bytes(dst_p, semantic.encode_png(idx))
    return dst


def mask_task(src: str, dst: str, out_hw) -> str:
    """A mask (0 = masked out, COLMAP's convention) resized with nearest neighbour."""
    import cv2

    dst_p = Path(dst)
    if not dst_p.exists():
        m = cv2.imread(src, cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise RecipeError(f"{src}: not a readable mask image")
        m = cv2.resize(m, (out_hw[1], out_hw[0]), interpolation=cv2.INTER_NEAREST)
        ok, buf = cv2.imencode(".png", np.where(m > 0, 255, 0).astype(np.uint8))
        atomic_write_bytes(dst_p, buf.tobytes())
    return dst


# -- the stage -------------------------------------------------------------------------------
def _sequence_info(recipe: Recipe, seq, sw: int, sh: int, fps) -> tuple[dict, tuple[int, int], str | None]:
    """(frames.json entry, output (H, W), source camera as JSON or None) of a sequence:
    undistorted PINHOLE at the output size when calibrated, else the source at the output width
    (aspect ratio kept for self-calibration: square pixels)."""
    H, W = recipe.frames.size
    cam = _source_camera(recipe, sw, sh)
    if cam is not None:
        import pycolmap

        und = pycolmap.undistort_camera(pycolmap.UndistortCameraOptions(), cam)
        K = Camera.from_params(und.focal_length_x, und.focal_length_y, und.principal_point_x,
                               und.principal_point_y, und.width, und.height).resize(W, H)  # fmt: skip
        out_hw = (H, W)
        cam_json = json.dumps(_camera_json(cam), sort_keys=True)
        info = {"calibrated": True, "source_camera": _camera_json(cam),
                "camera": {"model": "PINHOLE", "width": W, "height": H, "params": list(K.params())}}  # fmt: skip
    else:
        out_hw = (max(16, int(round(W * sh / sw))), W)
        cam_json = None
        info = {"calibrated": False, "source_camera": None, "camera": None}
    info.update({
        "source_size": [sw, sh], "source_fps": fps, "image_size": list(out_hw),
        "scale": [out_hw[1] / sw, out_hw[0] / sh],
        "source": seq.images if seq.images is not None else seq.video,
    })  # fmt: skip
    return info, out_hw, cam_json


def _matching_files(folder: Path, fl: list[dict], from_files: bool, exts: tuple[str, ...]):
    """(frame, file) for every frame with a file of the same name in ``folder`` (the source
    image's name; ``<index:06d>`` for a video frame)."""
    for f in fl:
        src_name = Path(f["source"].split("#")[0]).stem if from_files else f"{f['index']:06d}"
        hit = next((c for c in (folder / f"{src_name}{e}" for e in exts) if c.exists()), None)
        if hit is not None:
            yield f, hit


def _mask_tasks(recipe: Recipe, seq, fl: list[dict], from_files: bool, out: Path) -> list[tuple]:
    """Resize tasks of the sequence's masks (the frames that have one get ``mask``)."""
    mdir = recipe.resolve(recipe.masks.format(sequence=seq.name))
    tasks = []
    for f, hit in _matching_files(mdir, fl, from_files, (".png", ".jpg", ".png.png")):
        f["mask"] = f"masks/{seq.name}/{f['frame_id']}.png"
        tasks.append((str(hit), str(out / f["mask"]), tuple(recipe.frames.size)))
    return tasks


def _label_tasks(recipe: Recipe, seq, fl: list[dict], from_files: bool, out: Path, source_wh) -> list[tuple]:
    """Conversion tasks of the sequence's labels (the frames that have one get ``label``)."""
    ldir = recipe.labels_dir(seq)
    tasks = []
    for f, hit in _matching_files(ldir, fl, from_files, (".png",)) if ldir is not None else ():
        f["label"] = f"labels/{seq.name}/{f['frame_id']}.png"
        tasks.append((str(hit), str(out / f["label"]), tuple(source_wh)))
    return tasks


def _plan_tasks(recipe: Recipe, frames: list[dict], conf: dict, out: Path) -> tuple[dict, list, list, list, list]:
    """(sequence infos, image tasks, video tasks, mask tasks, label tasks) of the planned
    frames."""
    by_seq: dict[str, list[dict]] = {}
    for f in frames:
        by_seq.setdefault(f["sequence"], []).append(f)
    seq_info = {}
    tasks_img, tasks_vid, tasks_mask, tasks_label = [], [], [], []
    for seq in recipe.sequences:
        idx, files, fps, (sw, sh) = _source_frames(recipe, seq)
        seq_info[seq.name], out_hw, cam_json = _sequence_info(recipe, seq, sw, sh, fps)
        fl = by_seq.get(seq.name, [])
        args = (cam_json, out_hw, conf["interpolation"], int(conf["png_compression"]))
        if files is not None:
            pos = {i: k for k, i in enumerate(idx)}
            for f in fl:
                tasks_img.append((files[pos[f["index"]]], str(out / f["image"]), (sw, sh), *args))
        else:
            tasks_vid.append((str(recipe.resolve(seq.video)), [f["index"] for f in fl],
                              [str(out / f["image"]) for f in fl], *args))  # fmt: skip
        if recipe.masks is not None:
            tasks_mask += _mask_tasks(recipe, seq, fl, files is not None, out)
        tasks_label += _label_tasks(recipe, seq, fl, files is not None, out, (sw, sh))
    return seq_info, tasks_img, tasks_vid, tasks_mask, tasks_label


def main(conf: dict, recipe: Recipe, out: Path, overwrite: bool = False, *, executor=None,
         checkpoint=None) -> Path:  # fmt: skip
    """Write ``out/images/...`` and ``out/frames.json``; returns ``out/frames.json``.

    ``conf``: ``interpolation`` (area|linear|cubic|lanczos), ``png_compression`` (0-9).
    Frames already written (a resumed build) are kept; ``overwrite`` rewrites everything.
    """
    from .executor import LocalExecutor

    conf = {**confs["default"], **(conf or {})}
    out = Path(out)
    index_path = out / "frames.json"
    if index_path.exists() and not overwrite:
        return index_path
    if overwrite:
        import shutil

        shutil.rmtree(out / "images", ignore_errors=True)
        shutil.rmtree(out / "masks", ignore_errors=True)
        shutil.rmtree(out / "labels", ignore_errors=True)
    executor = executor or LocalExecutor()
    frames = plan_frames(recipe)
    seq_info, tasks_img, tasks_vid, tasks_mask, tasks_label = _plan_tasks(recipe, frames, conf, out)
    done = lambda i, r: checkpoint() if checkpoint else None  # noqa: E731
    executor.run_all(image_task, tasks_img, desc="frames", on_done=done)
    timings = executor.run_all(video_task, tasks_vid, desc="frames (videos)", on_done=done)
    _record_timings(out, [s.name for s in recipe.sequences if s.images is None], timings)
    executor.run_all(mask_task, tasks_mask, desc="masks", on_done=done)
    if tasks_label:
        executor.run_all(label_task, tasks_label, desc="labels", on_done=done)
    atomic_write_json(index_path, {"size": list(recipe.frames.size), "sequences": seq_info, "frames": frames})
    return index_path


def _record_timings(out: Path, names: list[str], timings: list[dict]) -> None:
    """One log line per decoded video, and its figures in :data:`TIMINGS_FILE` (not an output):
    ms per decoded frame (grab), per sampled frame (retrieve, undistort + resize, PNG write),
    sampled frames/s, the task's peak memory and per sampled frame its decode ms."""
    figs = []
    for name, st in ((n, st) for n, st in zip(names, timings, strict=True) if st["written"]):
        n, k, mb = st["decoded"], st["written"], st["peak_rss_mb"]
        figs.append(f := {"sequence": name, "decoded": n, "sampled": k, "grab_ms_per_frame": round(st["grab_s"] * 1e3 / n, 3),
                          **{f"{s}_ms_per_sample": round(st[f"{s}_s"] * 1e3 / k, 3) for s in ("retrieve", "process", "write")},
                          "sampled_frames_per_s": round(k / st["wall_s"], 3),
                          "peak_rss_mb": None if mb is None else round(mb, 1), "decode_ms": st["frames"]})  # fmt: skip
        log.info(f"{name}: {k} of {n} video frames, decode {f['grab_ms_per_frame']:.1f} ms/frame, "
                 f"{f['sampled_frames_per_s']:.2f} sampled frames/s, peak {f['peak_rss_mb']} MiB")
    if figs:
        atomic_write_json(out / TIMINGS_FILE, {"videos": figs})


def read_frames_json(frames_dir: Path) -> dict:
    return json.loads((Path(frames_dir) / "frames.json").read_text())


def source_to_output_pixels(seq_info: dict, uv_source: np.ndarray, distorted_camera=None,
                            output_camera: Camera | None = None) -> np.ndarray:  # fmt: skip
    """Map source-image pixels (e.g. GCP observations) to the undistorted output frames.

    Calibrated sequences go through the recipe's camera; self-calibrated ones through the
    source->work scale and the SfM camera ``distorted_camera`` (a pycolmap.Camera at the work
    size). ``output_camera`` is the frame's undistorted pinhole camera."""
    uv = np.asarray(uv_source, dtype=np.float64).reshape(-1, 2)
    if seq_info["calibrated"]:
        cam = camera_from_json(seq_info["source_camera"])
    else:
        if distorted_camera is None:
            raise ValueError("a self-calibrated sequence needs the SfM camera")
        uv = uv * np.asarray(seq_info["scale"])
        cam = distorted_camera
    xy = np.asarray(cam.cam_from_img(uv), dtype=np.float64).reshape(-1, 2)
    K = output_camera.K
    return np.c_[K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]]
