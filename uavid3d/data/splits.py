"""Split frame lists, monodepth2 style: ``<dir>/<split>_files.txt`` with one line per frame,
``<scene> <frame_id>`` (``#`` starts a comment), and a ``README.md`` beside them.

Splits go by sequence and scene, never by frame: neighbouring video frames are near copies, so a
frame-level split leaks the test set into training. A scene is the unit (it groups sequences that
share ground); ``check`` refuses a scene that appears in both train and test.

* Real data: UAVid's own ``train/``, ``valid/``, ``test/`` sequence folders decide.
  ``uavid3d splits make UAVID_ROOT --data DATASET`` reads which sequence sits in which folder of
  the user's UAVid copy and which scene of the built dataset holds it; nothing here lists
  sequences. A scene whose sequences come from different UAVid folders goes, whole, to the most
  held-out of them (test > val > train), and the README says so.
* Synthetic presets: :data:`SYNTHETIC_SCENE_SPLITS` assigns whole scenes;
  ``uavid3d splits synthetic DATASET`` writes the frame lists of a built synthetic dataset into
  ``DATASET/splits`` (the frames a scene publishes depend on the build, so no list is shipped).
"""

from __future__ import annotations

import datetime as _dt
import os
import re
from pathlib import Path

from ..errors import InputError

__all__ = [
    "SPLITS",
    "SYNTHETIC_SCENE_SPLITS",
    "split_file",
    "read_split",
    "write_split",
    "resolve_split_file",
    "scan_uavid",
    "make_uavid_splits",
    "make_scene_splits",
    "check_splits",
    "find_split_dirs",
]

SPLITS = ("train", "val", "test")
_HELD_OUT = {"train": 0, "val": 1, "test": 2}  # a mixed scene goes to the highest
# The UAVid release names its folders train/valid/test (uavid_train/... in some archives).
_UAVID_FOLDERS = {"train": "train", "uavid_train": "train", "valid": "val", "val": "val",
                  "uavid_val": "val", "uavid_valid": "val", "test": "test",
                  "uavid_test": "test"}  # fmt: skip
# Whole synthetic scenes per split: flat and hilly terrain in train, a different flat geometry
# (shallow pitch) to calibrate fixed factors on, and the hardest unseen case (hilly + water)
# held out.
SYNTHETIC_SCENE_SPLITS = {
    "flat-urban": "train",
    "hilly-mixed": "train",
    "flat-shallow": "val",
    "hilly-lake": "test",
}
_TOKEN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def split_file(splits_dir, split: str) -> Path:
    return Path(splits_dir) / f"{split}_files.txt"


def read_split(path) -> list[tuple[str, str]]:
    """``[(scene, frame_id), ...]`` of a frame list, in file order. Raises :class:`InputError`
    naming the line for a malformed or duplicate entry."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: split file missing") from None
    out, seen = [], {}
    for i, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2 or not all(_TOKEN.match(p) for p in parts):
            raise InputError(f"{path}:{i}: expected '<scene> <frame_id>', got {line!r}")
        key = (parts[0], parts[1])
        if key in seen:
            raise InputError(f"{path}:{i}: {parts[0]} {parts[1]} already listed on line {seen[key]}")
        seen[key] = i
        out.append(key)
    return out


def write_split(path, entries, header: str = "") -> Path:
    from ..store import atomic_write_bytes

    lines = [f"# {h}" for h in header.splitlines()] + [f"{s} {f}" for s, f in entries]
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return Path(path)


def repo_splits_dir() -> Path:
    """The repository's ``splits/`` (present in a source checkout / editable install)."""
    return Path(__file__).resolve().parents[2] / "splits"


def resolve_split_file(root, index: dict, split: str, splits_dir=None) -> Path:
    """Where the loader finds ``split``: a path to a list, or ``<split>_files.txt`` in
    ``splits_dir`` / ``ROOT/splits`` / the repository's ``splits/<dataset name>``."""
    if split.endswith(".txt") or os.sep in split:
        return Path(split)
    if split not in SPLITS:
        raise InputError(f"split must be one of {SPLITS + ('all',)} or a path to a frame list, got {split!r}")
    if splits_dir is not None:
        candidates = [Path(splits_dir)]
    else:
        candidates = [Path(root) / "splits", repo_splits_dir() / str(index.get("name", "uavid3d"))]
    for d in candidates:
        if split_file(d, split).exists():
            return split_file(d, split)
    raise InputError(
        f"no {split}_files.txt in {', '.join(str(c) for c in candidates)}; make the split "
        f"with `uavid3d splits make UAVID_ROOT --data {root}` (real data) or `uavid3d splits "
        f"synthetic {root}` (synthetic presets), pass splits=DIR, or use split='all'"
    )


# -- making --------------------------------------------------------------------------------------
def scan_uavid(uavid_root) -> dict[str, str]:
    """``{sequence: split}`` from the user's UAVid copy (``train/``, ``valid/``, ``test/``
    folders of ``seqN/`` sequence folders). Raises when a sequence sits in two folders."""
    root = Path(uavid_root)
    if not root.is_dir():
        raise InputError(f"{root}: UAVid folder does not exist (want train/, valid/, test/ inside)")
    where: dict[str, list[str]] = {}
    found = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        split = _UAVID_FOLDERS.get(folder.name.lower())
        if split is None:
            continue
        found.append(folder.name)
        for seq in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")):
            where.setdefault(seq.name, []).append(split)
    if not found:
        raise InputError(f"{root}: no train/, valid/ or test/ folder; is this a UAVid copy?")
    twice = {s: v for s, v in where.items() if len(v) > 1}
    if twice:
        raise InputError(f"{root}: sequences in more than one split folder: {twice}")
    if not where:
        raise InputError(f"{root}: the split folders {found} hold no sequence folders")
    return {s: v[0] for s, v in where.items()}


def _dataset_frames(data_root):
    from ..store import read_dataset
    from .dataset import HOW_TO_GET, DatasetNotFoundError

    if not (Path(data_root) / "dataset.json").exists():
        raise DatasetNotFoundError(f"{data_root}: no dataset.json. {HOW_TO_GET}")
    index, scenes = read_dataset(data_root)
    return index, {s.scene_id: s.frames for s in scenes}


def _write_all(out, per_split, readme: str) -> dict:
    from ..store import atomic_write_bytes

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for split in SPLITS:
        write_split(split_file(out, split), per_split.get(split, []),
                    header=f"uavid3d split '{split}': <scene> <frame_id> per line (see README.md)")  # fmt: skip
    atomic_write_bytes(out / "README.md", readme.encode())
    return {s: len(per_split.get(s, [])) for s in SPLITS}


def _table(per_split, scene_split) -> str:
    rows = ["| split | scenes | frames |", "| --- | --- | --- |"]
    for split in SPLITS:
        scenes = sorted(s for s, v in scene_split.items() if v == split)
        rows.append(f"| {split} | {', '.join(scenes) or '-'} | {len(per_split.get(split, []))} |")
    return "\n".join(rows)


def make_uavid_splits(uavid_root, data_root, out) -> dict:
    """Write ``out/{train,val,test}_files.txt`` and ``out/README.md`` for a dataset built from
    UAVid, following the sequence folders of the user's UAVid copy. Returns frame counts."""
    seq_split = scan_uavid(uavid_root)
    index, frames = _dataset_frames(data_root)
    unknown = sorted({r.sequence for fs in frames.values() for r in fs} - set(seq_split))
    if unknown:
        raise InputError(
            f"{uavid_root}: the dataset {data_root} holds sequences that are in none of the "
            f"UAVid split folders: {unknown}; point UAVID_ROOT at the full UAVid copy"
        )
    scene_split, mixed = {}, []
    for scene, fs in frames.items():
        got = {seq_split[r.sequence] for r in fs}
        if not got:
            continue
        scene_split[scene] = max(got, key=_HELD_OUT.__getitem__)
        if len(got) > 1:
            seqs = sorted({f"{r.sequence} ({seq_split[r.sequence]})" for r in fs})
            mixed.append(f"- `{scene}` holds {', '.join(seqs)}: all of it goes to "
                         f"**{scene_split[scene]}** so no ground is shared across splits.")  # fmt: skip
    per_split = {s: [] for s in SPLITS}
    for scene, fs in sorted(frames.items()):
        if scene in scene_split:
            per_split[scene_split[scene]] += [(scene, r.frame_id) for r in fs]
    seq_lines = "\n".join(f"- {s}: {v}" for s, v in sorted(seq_split.items()))
    readme = f"""# UAVid-3D-Scenes splits (derived from UAVid's own split)

Made by `uavid3d splits make {uavid_root} --data {data_root} --out {out}` on
{_dt.date.today().isoformat()}. Each line of `<split>_files.txt` is `<scene> <frame_id>`.

UAVid's `train/`, `valid/` and `test/` sequence folders decide the split; a scene (a group of
sequences over the same ground) is never divided between splits.

{_table(per_split, scene_split)}

{"Scenes whose sequences come from different UAVid folders:" if mixed else "No scene mixes UAVid folders."}
{chr(10).join(mixed)}

Sequences found in the UAVid copy:

{seq_lines}

Check with `uavid3d splits check {out} --data {data_root}`.
"""
    return _write_all(out, per_split, readme)


def make_scene_splits(data_root, assignment: dict[str, str], out, *, title: str,
                      command: str) -> dict:  # fmt: skip
    """Frame lists that put whole scenes in splits (``assignment``: scene -> split)."""
    index, frames = _dataset_frames(data_root)
    bad = {s: v for s, v in assignment.items() if v not in SPLITS}
    if bad:
        raise InputError(f"unknown split names in the assignment: {bad}")
    missing = sorted(set(frames) - set(assignment))
    if missing:
        raise InputError(f"{data_root}: scenes with no split assigned: {missing}")
    per_split = {s: [] for s in SPLITS}
    for scene, fs in sorted(frames.items()):
        per_split[assignment[scene]] += [(scene, r.frame_id) for r in fs]
    absent = sorted(set(assignment) - set(frames))
    readme = f"""# {title}

Made by `{command}` on {_dt.date.today().isoformat()}. Each line of `<split>_files.txt` is
`<scene> <frame_id>`; whole scenes go to one split (neighbouring frames would leak).

{_table(per_split, {s: v for s, v in assignment.items() if s in frames})}
{f"{chr(10)}Scenes of the assignment not in this dataset: {', '.join(absent)}.{chr(10)}" if absent else ""}
Check with `uavid3d splits check {out} --data {data_root}`.
"""
    return _write_all(out, per_split, readme)


# -- checking ------------------------------------------------------------------------------------
def find_split_dirs(base="splits") -> list[Path]:
    """The folders of ``base`` that hold frame lists (what ``splits check`` checks by default)."""
    base = Path(base)
    if not base.is_dir():
        return []
    return sorted(p for p in base.iterdir() if p.is_dir() and any(p.glob("*_files.txt")))


def check_splits(splits_dir, data_root=None) -> tuple[list[str], list[str]]:
    """``(problems, notes)`` of the frame lists in ``splits_dir``: malformed lines, a frame in
    two splits, a scene in both train and test; with ``data_root`` also every listed frame must
    exist in the dataset (record and its files, or its packed shard)."""
    d = Path(splits_dir)
    order = {s: i for i, s in enumerate(SPLITS)}
    files = sorted(d.glob("*_files.txt"), key=lambda f: (order.get(f.name[: -len("_files.txt")], 9), f.name))
    problems, notes = [], []
    if not files:
        return [f"{d}: no *_files.txt frame lists"], notes
    lists = {}
    for f in files:
        try:
            lists[f.name[: -len("_files.txt")]] = read_split(f)
        except InputError as e:
            problems.append(str(e))
    where: dict[tuple[str, str], str] = {}
    scenes_of: dict[str, set[str]] = {}
    for split, entries in lists.items():
        scenes_of[split] = {s for s, _ in entries}
        for e in entries:
            if e in where:
                problems.append(f"{d}: {e[0]} {e[1]} is in both {where[e]} and {split}")
            where.setdefault(e, split)
    both = sorted(scenes_of.get("train", set()) & scenes_of.get("test", set()))
    if both:
        problems.append(f"{d}: scenes in both train and test (the test set leaks): {both}")
    for a, b in (("train", "val"), ("val", "test")):
        shared = sorted(scenes_of.get(a, set()) & scenes_of.get(b, set()))
        if shared:
            notes.append(f"{d}: scenes shared by {a} and {b}: {shared}")
    if data_root is not None:
        problems += _check_exist(d, lists, Path(data_root))
    for split, entries in lists.items():
        notes.append(f"{d}: {split}: {len(entries)} frames in {len(scenes_of[split])} scenes")
    return problems, notes


def _check_exist(d, lists, root) -> list[str]:
    import json

    from ..store import StoreError, read_scene
    from .packed import PackedScene, shard_path

    if not (root / "dataset.json").exists():
        return [f"{root}: no dataset.json (not a uavid3d dataset root)"]
    scenes = {}
    for s in json.loads((root / "dataset.json").read_text()).get("scenes", []):
        try:
            if (root / s / "MANIFEST.json").exists():
                scenes[s] = ("files", read_scene(root / s))
            elif shard_path(root / "packed", s).exists():
                scenes[s] = ("packed", PackedScene(shard_path(root / "packed", s)))
        except StoreError as e:
            scenes[s] = ("error", str(e))
    problems = []
    for split, entries in lists.items():
        missing = []
        for scene, fid in entries:
            layout, sc = scenes.get(scene, (None, None))
            if layout is None:
                missing.append(f"{scene} {fid} (no scene {scene!r} in {root})")
            elif layout == "error":
                missing.append(f"{scene} {fid} ({sc})")
            elif fid not in {r.frame_id for r in sc.frames}:
                missing.append(f"{scene} {fid} (not in the scene's frames)")
            elif layout == "files" and not (sc.rgb_path(fid).is_file() and sc.depth_path(fid).is_file()):
                missing.append(f"{scene} {fid} (image or depth file missing)")
        if missing:
            head = "; ".join(missing[:10]) + (f"; ... {len(missing) - 10} more" if len(missing) > 10 else "")
            problems.append(f"{split_file(d, split)}: {len(missing)} listed frame(s) missing: {head}")
    return problems
