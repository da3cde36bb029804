"""``uavid3d evaluate`` across processes, and what every method of one frame shares.

* :class:`FrameTiles`: the scene's GDEM tiles seen by one frame: the view query (and the AGL
  below the camera) is made once per frame, whichever method asks first, and handed to the
  others (``tandepth``, ``tandepth-detrend`` and ``tandepth-robust`` query the same view).
* :func:`score_parallel`: the frames of each scene in contiguous chunks on a process pool
  (spawn). Each chunk opens the dataset, decodes its frames and runs every method on each, as
  the serial loop does; the rows come back in frame order and the error maps (the first
  ``error_maps`` frames a method scaled, per scene) are chosen from the chunks in order, so
  ``per_frame.csv``, ``summary.json`` and the maps are those of one worker (timings aside).
  A scene whose methods carry state from frame to frame (``reset`` overridden: temporal
  smoothing) is one chunk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["FrameTiles", "score_parallel", "stateful"]


class FrameTiles:
    """A tile store as one frame sees it: :meth:`query_view` and :meth:`agl` memoised for that
    frame (the same arrays are returned to every method); anything else is the store's."""

    def __init__(self, store):
        self.store = store
        self._views: dict = {}
        self._agl: dict = {}

    def query_view(self, camera, cam_from_world, max_depth):
        key = (id(camera), id(cam_from_world), float(max_depth))
        hit = self._views.get(key)
        if hit is None or hit[0] is not camera or hit[1] is not cam_from_world:
            hit = (camera, cam_from_world, self.store.query_view(camera, cam_from_world, max_depth))
            self._views[key] = hit
        return hit[2]

    def agl(self, cam_from_world):
        hit = self._agl.get(id(cam_from_world))
        if hit is None or hit[0] is not cam_from_world:
            hit = (cam_from_world, self.store.agl(cam_from_world))
            self._agl[id(cam_from_world)] = hit
        return hit[1]

    def __getattr__(self, name):
        return getattr(self.store, name)


def stateful(built) -> bool:
    """Whether a method carries state between frames (it overrides ``Method.reset``)."""
    from ..scaling import Method

    return any(type(m).reset is not Method.reset for _, m in built)


@dataclass
class _Chunk:
    """One task: consecutive frames of a scene (in evaluation order)."""

    data: str
    pred: str
    kind: str
    scene_id: str
    frame_ids: list
    built: list
    tiles_root: str | None
    agl_source: str
    error_maps: int


@dataclass
class _ChunkResult:
    rows: list = field(default_factory=list)
    maps: list = field(default_factory=list)  # (scene, label, file name, png bytes), in order
    n_no_gt: int = 0


_SCENES: dict = {}  # per worker process: dataset path -> {scene_id: scene}
_TILES: dict = {}  # per worker process: tile root -> TileStore (its LRU cache lives on)


def _scene(data: str, scene_id: str):
    from .evaluate import open_scenes

    if data not in _SCENES:
        _SCENES[data] = {s.scene_id: s for s in open_scenes(data)}
    return _SCENES[data][scene_id]


def _run_chunk(c: _Chunk) -> _ChunkResult:
    from ..geo.tiles import TileStore
    from ..metrics import resize_prediction
    from .evaluate import FrameItem, Predictions, _Run, _score_frame

    sc = _scene(c.data, c.scene_id)
    recs = {r.frame_id: r for r in sc.frames}
    preds = Predictions(c.pred, kind=c.kind)
    run = _Run(None, c.error_maps)
    if c.tiles_root is not None:
        if c.tiles_root not in _TILES:
            _TILES[c.tiles_root] = TileStore(c.tiles_root)
        run.tiles[c.scene_id] = _TILES[c.tiles_root]
    for _, m in c.built:
        m.reset()
    for fid in c.frame_ids:
        gt = sc.load_depth(fid)
        rel = resize_prediction(preds.load(preds.path(c.scene_id, fid)), gt.shape)
        _score_frame(run, FrameItem(sc, recs[fid], gt, rel), c.built, kind=c.kind,
                     agl_source=c.agl_source)  # fmt: skip
    return _ChunkResult(run.rows, run.maps, run.n_no_gt)


def _chunks(frame_ids: list, n: int, whole: bool) -> list[list]:
    if whole or n <= 1:
        return [frame_ids]
    size = max(1, math.ceil(len(frame_ids) / (4 * n)))
    return [frame_ids[i:i + size] for i in range(0, len(frame_ids), size)]


def score_parallel(run, plan: list, built, *, data, preds, agl_source: str, workers: int,
                   start_scene) -> None:  # fmt: skip
    """Score the frames of ``plan`` (``[(scene, [frame_id, ...])]``, in evaluation order) on
    ``workers`` processes into ``run`` (rows, per-scene rows, error maps, counts) exactly as the
    serial loop would; ``start_scene(scene)`` prepares a scene (its tiles) in this process."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from ..store import atomic_write_bytes

    whole = stateful(built)
    tasks = []
    for sc, fids in plan:
        start_scene(sc)
        t = run.tiles.get(sc.scene_id)
        root = str(Path(t.root).resolve()) if t is not None else None
        for part in _chunks(fids, workers, whole):
            tasks.append(_Chunk(str(data), str(preds.root), preds.kind, sc.scene_id, part, built,
                                root, agl_source, run.error_maps))  # fmt: skip
    with ProcessPoolExecutor(max(1, min(workers, len(tasks))),
                             mp_context=mp.get_context("spawn")) as pool:  # fmt: skip
        for res in pool.map(_run_chunk, tasks):
            for row in res.rows:
                run.rows.append(row)
                run.per.setdefault(row["scene"], {}).setdefault(row["method"], []).append(row)
            run.n_no_gt += res.n_no_gt
            for sid, label, name, png in res.maps:
                k = (sid, label)
                if run.maps_done.get(k, 0) < run.error_maps:
                    run.maps_done[k] = run.maps_done.get(k, 0) + 1
                    atomic_write_bytes(run.out / "error_maps" / sid / name, png)
