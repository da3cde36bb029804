"""``generate``: one preset, one seed -> the whole synthetic output folder (layout in the package
docstring, :mod:`uavid3d.synth`). Same preset, seed, frames and size -> the same bytes."""

from __future__ import annotations

import io
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .. import PROTOCOL_VERSION, __version__
from ..camera import Camera
from ..errors import InputError
from ..store import (
    FrameRecord,
    SceneMeta,
    SceneWriter,
    atomic_write_bytes,
    atomic_write_json,
    encode_rgb_png,  # fmt: skip
    write_dataset_index,
)
from ..store.semantic import from_colors
from . import sensors
from .flight import camera_poses, make_camera
from .predictions import MODELS, SequencePredictor, model_card
from .presets import Preset, get_preset, preset_to_dict
from .render import Renderer
from .world import World, build_world

__all__ = ["generate", "scene_id_of"]

DEFAULT_LENS_DISTORTION = (-0.12, 0.035, 0.0004, -0.0003)


def scene_id_of(preset_name: str, area: str) -> str:
    return f"{preset_name}-{area}"


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def generate(
    preset: str,
    out,
    *,
    seed: int = 0,
    frames: int | None = None,
    size=None,
    preview: bool = False,
    distortion=None,
    video: bool = False,
    progress: bool = True,
    timings: dict | None = None,
    srt: bool = False,
    sequences=None,
) -> Path:
    """Write the synthetic world of ``preset`` to ``out`` and return ``out``.

    Args:
        preset: a name of :data:`uavid3d.synth.PRESETS`.
        out: output folder (created; files in it are overwritten).
        seed: the world's seed; every random draw derives from it.
        frames: frames per sequence (default: the preset's).
        size: (H, W) of the frames (default: the preset's, 512x1024 except ``tiny``).
        preview: also write ``preview.png`` (frame, GT depth, LiDAR and GDEM overlays).
        distortion: lens distortion of the raw frames: ``True`` for a typical wide-angle lens
            (:data:`DEFAULT_LENS_DISTORTION`), or OpenCV ``(k1, k2, p1, p2)``; the GT stays
            pinhole (what the builder's undistortion must recover). Default: the preset's.
        video: also write ``sequences/<seq>/<seq>.mp4`` (MPEG-4 part 2, at the sequence fps).
        progress: tqdm progress bar on stderr.
        timings: if a dict is given, stage durations (s) are stored in it.
        srt: also write ``flightlog/<seq>.SRT``, the flight as DJI's per-frame video telemetry.
        sequences: render and record only these sequences (default: all). The world, its LiDAR,
            GDEM and GCP targets are the whole preset's, so every file of a rendered sequence
            is the same as in a full synthesis; a GT scene is written for each area that has
            a rendered sequence.
    """
    t_start = time.perf_counter()
    tm = timings if timings is not None else {}
    p = _with_distortion(get_preset(preset).with_overrides(frames=frames, size=size), distortion)
    keep = _kept(p, sequences)  # before anything is written
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    run = _world_and_flights(p, seed, out, keep)
    tm["world_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    scans, lidar_files = _write_lidar(run)
    tm["lidar_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    gd, gdem_rel = _write_gdem(run)
    tm["gdem_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    areas_used = [a.spec.name for a in run.world.areas
                  if any(f["area"] == a.spec.name for f in run.rendered)]  # fmt: skip
    writers = {a: SceneWriter(out / "gt", _scene_meta(run, a, lidar_files, gdem_rel))
               for a in areas_used}  # fmt: skip
    renderer = Renderer(run.world)
    preview_frame = _render_frames(run, renderer, writers, video, preview, progress)
    tm["frames_s"] = time.perf_counter() - t0

    _write_records(run, writers, areas_used, srt=srt)
    info = _world_info(run, gd, gdem_rel, lidar_files, scans)
    atomic_write_json(out / "world.json", _jsonable(info))
    if preview and preview_frame is not None:
        from .preview import write_preview

        t0 = time.perf_counter()
        write_preview(out / "preview.png", run.world, run.cam, *preview_frame, scans, gd,
                      renderer=renderer)  # fmt: skip
        tm["preview_s"] = time.perf_counter() - t0
    tm["total_s"] = time.perf_counter() - t_start
    return out


@dataclass
class _Run:
    """What every step of one :func:`generate` call shares."""

    p: Preset  # with the call's overrides
    seed: int
    out: Path
    world: World
    cam: Camera
    trajs: dict  # sequence -> camera_poses(...)
    frames: list[dict]  # seq, index, area, pose, image, id: every sequence's
    keep: tuple[str, ...]  # the sequences rendered and recorded

    @property
    def rendered(self) -> list[dict]:
        return [f for f in self.frames if f["seq"] in self.keep]


def _with_distortion(p: Preset, distortion) -> Preset:
    if distortion is None or distortion is False:
        return p
    from dataclasses import replace

    dist = DEFAULT_LENS_DISTORTION if distortion is True else tuple(float(v) for v in distortion)
    if len(dist) != 4:
        raise ValueError(f"distortion must be (k1, k2, p1, p2), got {distortion!r}")
    return replace(p, camera=replace(p.camera, distortion=dist))


def _kept(p: Preset, sequences) -> tuple[str, ...]:
    names = [s.name for s in p.sequences]
    keep = tuple(names if sequences is None else sequences)
    unknown = sorted(set(keep) - set(names))
    if unknown or not keep:
        raise InputError(f"--sequences: preset {p.name!r} has sequences {names}, not {unknown or list(keep)}")
    return keep


def _world_and_flights(p: Preset, seed: int, out: Path, keep: tuple[str, ...]) -> _Run:
    """The world, the camera, every sequence's poses and the GCP targets (which need them:
    all of them, so that the targets do not depend on which sequences are rendered)."""
    world = build_world(p, seed)
    cam = make_camera(p.camera)
    trajs = {s.name: camera_poses(world, s) for s in p.sequences}
    frame_list = []
    for s in p.sequences:
        for i, T in enumerate(trajs[s.name]["poses"]):
            frame_list.append({"seq": s.name, "index": i, "area": s.area, "pose": T,
                               "image": f"{s.name}/Images/{i:06d}.png",
                               "id": FrameRecord.make_id(s.name, i)})  # fmt: skip
    world.scene("video")
    sensors.place_gcps(world, frame_list, cam)
    return _Run(p, seed, out, world, cam, trajs, frame_list, keep)


def _write_lidar(run: _Run) -> tuple[dict, dict[str, list[str]]]:
    """One ALS scan per area, written as tiles; returns the scans and each area's files."""
    lidar_files: dict[str, list[str]] = {}
    scans = {ar.spec.name: sensors.scan_lidar(run.world, ar) for ar in run.world.areas}
    for name, scan in scans.items():
        lidar_files[name] = sensors.write_lidar_tiles(run.world, [scan], run.out / "lidar")
    return scans, lidar_files


def _write_gdem(run: _Run) -> tuple[dict, str]:
    gd = sensors.make_gdem(run.world)
    gdem_rel = "gdem/" + sensors.gdem_name(gd["lat_c"], gd["lon_c"])
    sensors.write_gdem(gd, run.out / gdem_rel, run.world)
    return gd, gdem_rel


def _scene_meta(run: _Run, a: str, lidar_files: dict, gdem_rel: str) -> SceneMeta:
    """The GT scene of area ``a``: its metadata and ``sources`` (paths from the scene folder)."""
    p, geo, seed = run.p, run.p.geo, run.seed
    sid = scene_id_of(p.name, a)
    seqs = [s.name for s in p.sequences if s.area == a and s.name in run.keep]
    rel = "../../"
    return SceneMeta(
        scene_id=sid, crs=geo.crs, global_shift=run.world.global_shift,
        vertical_datum=geo.vertical_datum, depth_range=tuple(p.depth_range),
        image_size=tuple(p.camera.size), depth_format="png16",
        sources={
            "paths_relative_to": "scene folder",
            "sequences": {s: f"{rel}sequences/{s}" for s in seqs},
            "lidar": {"files": [rel + f for f in lidar_files.get(a, [])],
                      "crs": f"{geo.crs}+{geo.vertical_crs.split(':')[1]}",
                      "vertical_datum": geo.vertical_datum, "epoch": "older than the video",
                      "years_before_video": p.lidar.years_before_video},
            "gdem": {"files": [rel + gdem_rel], "crs": "EPSG:4326",
                     "vertical_datum": "WGS84 ellipsoidal", "product": "TanDEM-X 30 m EDEM-like",
                     "stated_noise_m": p.gdem.noise_m},
            "geoid": {"offset_m": geo.geoid_offset_m,
                      "definition": f"h_ellipsoidal = H_{geo.vertical_datum} + offset_m"},
            "gcp": {"file": rel + "gcp_list.txt", "format": "opendronemap",
                    "image_names": "relative to sequences/", "vertical_datum": geo.vertical_datum},
            "flightlog": {"files": {s: f"{rel}flightlog/{s}.csv" for s in seqs},
                          "abs_alt": "GPS, WGS84 ellipsoidal", "rel_alt": "barometric, above take-off",
                          "altitude_sync": "first record: take-off point on the ground below frame 0"},
            "predictions": {m: f"{rel}predictions/{m}" for m in p.predictions},
            "world": rel + "world.json",
        },
        extra={"generator": "uavid3d.synth", "preset": p.name, "seed": int(seed), "area": a,
               "sequences": seqs, "uavid3d_version": __version__},
    )  # fmt: skip


class _FrameWriter:
    """Writes one rendered frame: raw image and labels, GT (rgb, depth, pose) into its scene,
    the simulated predictions and, with ``video``, the sequence's MP4."""

    def __init__(self, run: _Run, writers: dict, video: bool):
        p = run.p
        self.run, self.writers, self.video, self.videos = run, writers, video, {}
        self.predictors = {
            (m, s.name): SequencePredictor(MODELS[m], run.seed, s.name, p.camera.size, s.frames)
            for m in p.predictions for s in p.sequences if s.name in run.keep}  # fmt: skip

    def __call__(self, f: dict, fr, raw) -> None:
        run, out = self.run, self.run.out
        if self.video:
            _video_frame(self.videos, out, f, run.p, (fr if raw is None else raw).rgb)
        rgb_png = encode_rgb_png(fr.rgb)
        raw_png = rgb_png if raw is None else encode_rgb_png(raw.rgb)
        labels = fr.labels if raw is None else raw.labels
        atomic_write_bytes(out / "sequences" / f["image"], raw_png)
        atomic_write_bytes(out / "sequences" / f["seq"] / "Labels" / f"{f['index']:06d}.png",
                           encode_rgb_png(labels))  # fmt: skip
        tr = run.trajs[f["seq"]]
        rec = FrameRecord(f["id"], f["seq"], f["index"], "dense", run.cam, f["pose"],
                          float(tr["agl"][f["index"]]))  # fmt: skip
        w = self.writers[f["area"]]
        w.add_file(f"rgb/{f['id']}.png", rgb_png)
        w.add_frame(rec, None, fr.depth, semantic=from_colors(fr.labels, name=f["id"]))
        for m in run.p.predictions:
            pred = self.predictors[(m, f["seq"])].predict(f["index"], fr.depth, fr.material)
            atomic_write_bytes(out / "predictions" / m / f"{f['id']}.npy", _npy_bytes(pred))


def _render_frames(run: _Run, renderer, writers: dict, video: bool, preview: bool,
                   progress: bool):  # fmt: skip
    """Render and write every frame; returns (frame, render) of the preview frame (the middle
    one of the first sequence) when ``preview``, else None."""
    write_frame = _FrameWriter(run, writers, video)
    cam, dist = run.cam, run.p.camera.distortion
    it = run.rendered
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"synth {run.p.name}", unit="frame")
    preview_frame = None
    # rendering (open3d + numpy) overlaps with encoding/writing/predictions of the last frame
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = None
        for f in it:
            fr = renderer.render(cam, f["pose"], noise_key=(f["seq"], f["index"]))
            raw = None
            if dist is not None:
                raw = renderer.render(
                    cam, f["pose"], distortion=dist, noise_key=(f["seq"], f["index"], "raw")
                )
            if pending is not None:
                pending.result()
            pending = pool.submit(write_frame, f, fr, raw)
            middle = f["index"] == len(run.trajs[f["seq"]]["poses"]) // 2
            if preview and preview_frame is None and middle:
                preview_frame = (f, fr)
        if pending is not None:
            pending.result()
    _video_close(write_frame.videos)
    return preview_frame


def _write_records(run: _Run, writers: dict, areas_used: list[str], *, srt: bool = False) -> None:
    """GCPs, flight logs, the predictions' model cards, the GT scenes and their index."""
    p, world, out = run.p, run.world, run.out
    # observed in every sequence's frames, then kept for the rendered ones: the pixel noise
    # draws do not depend on which sequences are rendered
    obs = sensors.gcp_observations(world, run.frames, run.cam, p.camera.distortion)
    images = {f["image"] for f in run.rendered}
    sensors.write_gcp_list(world, [o for o in obs if o["image"] in images], out / "gcp_list.txt")
    for s in [s for s in p.sequences if s.name in run.keep]:
        rows = sensors.flight_log(world, s, run.trajs[s.name])
        sensors.write_flight_log(rows, out / "flightlog" / f"{s.name}.csv")
        if srt:
            from .srt import write_srt

            write_srt(rows, out / "flightlog" / f"{s.name}.SRT", float(s.fps))
    for m in p.predictions:
        atomic_write_json(out / "predictions" / m / "model.json", model_card(MODELS[m]))
    for w in writers.values():
        w.close()
    write_dataset_index(out / "gt", [scene_id_of(p.name, a) for a in areas_used],
                        name=f"uavid3d-synth-{p.name}", protocol_version=PROTOCOL_VERSION,
                        extra={"generator": "uavid3d.synth", "seed": int(run.seed)})  # fmt: skip


def _world_info(run: _Run, gd: dict, gdem_rel: str, lidar_files: dict, scans: dict) -> dict:
    """The content of ``world.json``: truth and every parameter."""
    p, world, cam, trajs = run.p, run.world, run.cam, run.trajs
    geo, dist = p.geo, p.camera.distortion
    lon_c, lat_c = world.to_lonlat(world.areas[0].cx, world.areas[0].cy)
    return {
        "generator": "uavid3d.synth", "uavid3d_version": __version__, "preset": p.name, "seed": int(run.seed),
        "parameters": preset_to_dict(p),
        "crs": geo.crs, "vertical_crs": geo.vertical_crs, "vertical_datum": geo.vertical_datum,
        "global_shift": list(world.global_shift),
        "world_frame": "projected CRS coordinates minus global_shift, z up, heights orthometric",
        "geoid_offset_m": geo.geoid_offset_m,
        "geoid_definition": f"h_ellipsoidal = H_{geo.vertical_datum} + geoid_offset_m",
        "center_lonlat": [float(lon_c), float(lat_c)],
        "camera": {"K": cam.K.tolist(), "width": cam.width, "height": cam.height,
                   "model": "PINHOLE" if dist is None else "OPENCV",
                   "distortion_k1_k2_p1_p2": None if dist is None else list(dist),
                   "note": "raw frames in sequences/ are distorted when the model is OPENCV; gt/ is pinhole"},
        "rendered_sequences": list(run.keep),
        "sequences": {s.name: {"area": s.area, "kind": s.kind, "frames": s.frames, "fps": s.fps,
                               "home": trajs[s.name]["home"].tolist(), "rel_alt_m": trajs[s.name]["rel_alt"],
                               "scene": scene_id_of(p.name, s.area)} for s in p.sequences},
        "world": world.describe(),
        "epoch_changes": world.epoch_changes(),
        "gcps": world.gcps,
        "gdem": {"file": gdem_rel, "posts": list(gd["heights"].shape), "lon0": gd["lon0"],
                 "lat_top": gd["lat_top"], "dlon": gd["dlon"], "dlat": gd["dlat"],
                 "model": "post = footprint mean of terrain + response * (surface - terrain) "
                          "(LiDAR epoch) + N(0, noise_m) + geoid_offset_m",
                 **asdict(p.gdem)},
        "lidar": {"files": lidar_files, "crs": f"{geo.crs}+{geo.vertical_crs.split(':')[1]}",
                  "n_points": {k: int(len(v["xyz"])) for k, v in scans.items()}, **asdict(p.lidar)},
        "predictions": {m: model_card(MODELS[m]) for m in p.predictions},
    }  # fmt: skip


def _video_frame(videos: dict, out: Path, f: dict, p, rgb: np.ndarray) -> None:
    """Append a frame to its sequence's MP4 (written to a temp name, renamed when closed)."""
    import cv2

    seq = f["seq"]
    if seq not in videos:
        _video_close(videos)
        fps = next(s.fps for s in p.sequences if s.name == seq)
        final = out / "sequences" / seq / f"{seq}.mp4"
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(f".{seq}.tmp.mp4")
        wr = cv2.VideoWriter(
            str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (rgb.shape[1], rgb.shape[0])
        )
        if not wr.isOpened():
            raise RuntimeError(f"{final}: OpenCV cannot write MPEG-4 video here")
        videos[seq] = (wr, tmp, final)
    videos[seq][0].write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _video_close(videos: dict) -> None:
    import os

    for seq in list(videos):
        wr, tmp, final = videos.pop(seq)
        wr.release()
        os.replace(tmp, final)


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o
