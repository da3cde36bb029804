"""Inputs of ``uavid3d reproduce`` without ``--data``: the synthetic presets generated small
(their exact ground truth, ``gt/``, is the dataset), gathered into one dataset root and one
prediction folder per model, both of symbolic links (no data copied)::

    OUT/raw/<preset>-<frames>f-<H>x<W>-s<seed>/    uavid3d.synth output (kept, reused)
    OUT/data/dataset.json, OUT/data/<scene> -> ../raw/.../gt/<scene>
    OUT/pred/<model>/<scene> -> ../../raw/.../predictions/<model>, OUT/pred/<model>/model.json

The merging helpers also gather the demo's built scenes (one dataset root per scene) for the
report. The benchmark layer never imports the synthetic world; this top-layer module does.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

__all__ = ["synthetic_inputs", "merge_scenes", "merge_predictions", "REPRODUCE_FRAMES", "REPRODUCE_SIZE"]

REPRODUCE_FRAMES = 8
REPRODUCE_SIZE = (256, 512)


def _link(target: Path, link: Path) -> None:
    """``link`` -> ``target`` (relative), replacing a stale link."""
    link.parent.mkdir(parents=True, exist_ok=True)
    rel = os.path.relpath(target.resolve(), link.parent.resolve())
    if link.is_symlink() or link.exists():
        if link.is_symlink() and os.readlink(link) == rel:
            return
        link.unlink() if link.is_symlink() or link.is_file() else shutil.rmtree(link)
    link.symlink_to(rel, target_is_directory=target.is_dir())


def merge_scenes(scene_dirs, root) -> Path:
    """One dataset root (``dataset.json``) over published scene folders from anywhere."""
    from .. import PROTOCOL_VERSION
    from ..store import read_scene, write_dataset_index

    root = Path(root)
    ids = []
    for d in scene_dirs:
        sid = read_scene(d).scene_id
        _link(Path(d), root / sid)
        ids.append(sid)
    if len(set(ids)) != len(ids):
        raise ValueError(f"scene ids repeat across the merged folders: {ids}")
    write_dataset_index(root, ids, name="uavid3d-reproduce", protocol_version=PROTOCOL_VERSION)
    return root


def merge_predictions(by_scene: dict, root) -> list[Path]:
    """``by_scene``: scene -> model -> prediction folder; returns ``root/<model>`` per model,
    each holding ``<scene>`` links and the model card of its first folder."""
    models: dict[str, Path] = {}
    for scene, per_model in by_scene.items():
        for model, d in per_model.items():
            d = Path(d)
            _link(d, Path(root) / model / scene)
            card = d / "model.json"
            if model not in models and card.exists():
                shutil.copyfile(card, Path(root) / model / "model.json")
            models.setdefault(model, Path(root) / model)
    return list(models.values())


def _generate(preset: str, raw: Path, seed: int, frames: int, size) -> str:
    from ..synth import generate

    if not (raw / "world.json").exists():
        generate(preset, raw, seed=seed, frames=frames, size=size, progress=False)
    return str(raw)


def synthetic_inputs(out, presets, *, frames: int | None = REPRODUCE_FRAMES, size=REPRODUCE_SIZE,
                     seed: int = 0, workers: int | None = None) -> tuple[Path, list[Path]]:  # fmt: skip
    """Generate ``presets`` (``frames`` per sequence at ``size``; None: the preset's own) under
    ``out/raw`` unless there, one worker process each; return the merged dataset root and the
    prediction folders (module docstring)."""
    from ..store import read_dataset
    from . import worker_pool

    out = Path(out).resolve()
    tag = f"{frames or 'p'}f-{'x'.join(map(str, size)) if size else 'p'}-s{seed}"
    raws = {p: out / "raw" / f"{p}-{tag}" for p in presets}
    todo = [p for p in presets if not (raws[p] / "world.json").exists()]
    if todo:
        with worker_pool(min(workers or os.cpu_count() or 1, len(todo))) as pool:
            list(pool.map(_generate, todo, [raws[p] for p in todo], [seed] * len(todo),
                          [frames] * len(todo), [size] * len(todo)))  # fmt: skip
    scene_dirs, by_scene = [], {}
    for p in presets:
        _, scenes = read_dataset(raws[p] / "gt")
        for sc in scenes:
            scene_dirs.append(sc.dir)
            by_scene[sc.scene_id] = {m.name: m for m in sorted((raws[p] / "predictions").iterdir()) if m.is_dir()}
    data = merge_scenes(scene_dirs, out / "data")
    return data, merge_predictions(by_scene, out / "pred")
