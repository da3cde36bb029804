"""``uavid3d recipes propose SEQUENCES_DIR``: group sequences into scenes by visual overlap and
write one recipe per scene (the paper grouped UAVid's 42 sequences into 12 scenes by hand).

Method: a few keyframes per sequence (evenly spread, downscaled to ``max_size``), SIFT with
pycolmap, then matching (the sfm stage's exact matcher, :mod:`uavid3d.builder.sfm_match`)
with geometric verification between keyframes of *different* sequences: every pair when there
are few keyframes, otherwise the ``retrieval`` nearest
neighbours from a vocabulary tree built here from the keyframes themselves (never a
downloaded one; see :mod:`uavid3d.builder.sfm`). Two sequences are linked when some keyframe
pair has at least ``min_inliers`` verified matches; scenes are the connected components.

Sequences are found as ``SEQ/Images/*`` (UAVid, synthetic), ``SEQ/*.png|jpg`` or video files,
directly under SEQUENCES_DIR or under its ``train/``, ``valid/``, ``test/`` folders (a UAVid
root). The recipes copy every setting from ``--template`` (location, camera, georeferencing),
which nothing here can guess; without one they hold placeholders that ``recipes check``
reports until filled in.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import IMAGE_EXTENSIONS, RecipeError, list_images
from .recipe import _read_yaml, dump_recipe

__all__ = ["propose", "find_sequences", "Proposal"]

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".m4v")
SPLITS = ("train", "valid", "test")


@dataclass
class Proposal:
    scenes: dict[str, list[str]]
    recipes: list[Path] = field(default_factory=list)
    links: dict[str, int] = field(default_factory=dict)  # "seqA|seqB" -> best verified inliers
    sequences: dict[str, str] = field(default_factory=dict)  # name -> path (relative to inputs)


def find_sequences(root: Path) -> dict[str, Path]:
    """name -> image folder or video file."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: sequences folder not found")
    bases = [root / s for s in SPLITS if (root / s).is_dir()] or [root]
    found: dict[str, Path] = {}
    for base in bases:
        for p in sorted(base.iterdir()):
            if p.name.startswith("."):
                continue
            if p.is_dir():
                img = p / "Images" if (p / "Images").is_dir() else p
                if list_images(img):
                    name = p.name if p.name not in found else f"{base.name}-{p.name}"
                    found[name] = img
            elif p.suffix.lower() in VIDEO_EXTENSIONS:
                found[p.stem] = p
    if not found:
        raise InputError(f"{root}: no sequences (SEQ/Images/*{IMAGE_EXTENSIONS[0]}, SEQ/*.png or videos) found")
    return found


def _keyframes(src: Path, k: int, max_size: int, out_dir: Path, name: str) -> list[str]:
    """Write ``k`` evenly spread frames of a sequence, downscaled, as PNG; return their names."""
    import cv2

    frames = []
    if src.is_dir():
        files = list_images(src)
        pick = sorted({int(round(i)) for i in np.linspace(0, len(files) - 1, min(k, len(files)))})
        frames = [(i, cv2.imread(str(files[i]), cv2.IMREAD_COLOR)) for i in pick]
    else:
        cap = cv2.VideoCapture(str(src))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        want = sorted({int(round(i)) for i in np.linspace(0, max(0, n - 1), min(k, max(1, n)))})
        i = 0
        while want and cap.grab():  # sequential: seeking is not frame-accurate in every codec
            if i == want[0]:
                ok, img = cap.retrieve()
                if ok:
                    frames.append((i, img))
                want.pop(0)
            i += 1
        cap.release()
    names = []
    for i, img in frames:
        if img is None:
            raise InputError(f"{src}: unreadable frame {i}")
        s = max_size / max(img.shape[:2])
        if s < 1:
            img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
        rel = f"{name}/{i:06d}.png"
        (out_dir / name).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out_dir / rel), img)
        names.append(rel)
    return names


def _components(names: list[str], edges: list[tuple[str, str]]) -> list[list[str]]:
    parent = {n: n for n in names}

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    groups: dict[str, list[str]] = {}
    for n in names:
        groups.setdefault(find(n), []).append(n)
    return sorted((sorted(g) for g in groups.values()), key=lambda g: g[0])


def link_sequences(seqs: dict[str, Path], *, keyframes: int = 6, max_size: int = 1024, min_inliers: int = 20,
                   retrieval: int = 10, threads: int = 2, work: Path | None = None) -> dict[str, int]:  # fmt: skip
    """Best verified inlier count between keyframes of every pair of sequences that matched."""
    import pycolmap

    from .common import native_log
    from .sfm import _BASE, build_vocab_tree
    from .sfm_match import image_ids, match_and_verify, retrieval_pairs

    tmp = Path(work) if work else Path(tempfile.mkdtemp(prefix="uavid3d-propose-"))
    try:
        img_dir = tmp / "keyframes"
        names = []
        for name, src in seqs.items():
            names += _keyframes(src, keyframes, max_size, img_dir, name)
        db = tmp / "keyframes.db"
        log = tmp / "colmap.log"
        seq_of = {n: n.split("/")[0] for n in names}
        pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:] if seq_of[a] != seq_of[b]]
        with native_log(log):
            pycolmap.Database.open(str(db)).close()
            ro = pycolmap.ImageReaderOptions()
            pycolmap.import_images(str(db), str(img_dir), camera_mode=pycolmap.CameraMode.PER_FOLDER,
                                   image_names=names, options=ro)  # fmt: skip
            eo = pycolmap.FeatureExtractionOptions()
            eo.num_threads = threads
            eo.sift.max_num_features = 4096
            eo.sift.estimate_affine_shape = True  # other headings over the same place
            pycolmap.extract_features(str(db), str(img_dir), image_names=names, reader_options=ro,
                                      camera_mode=pycolmap.CameraMode.PER_FOLDER, extraction_options=eo,
                                      device=pycolmap.Device.cpu)  # fmt: skip
            ids = image_ids(db)
            pair_ids = [(ids[a], ids[b]) for a, b in pairs]
            if len(pairs) > 5000:  # retrieval instead of all pairs
                vocab = build_vocab_tree(db, tmp / "vocab.bin", words=1024, seed=0)
                name_of = {i: n for n, i in ids.items()}
                pair_ids = [(a, b) for a, b in retrieval_pairs(str(db), str(vocab), num_images=retrieval)
                            if seq_of[name_of[a]] != seq_of[name_of[b]]]  # fmt: skip
            # the sfm stage's exact matcher and verification (repeatable), with a looser inlier floor
            conf = dict(_BASE, num_threads=threads, seed=0, min_num_inliers=max(8, min(15, min_inliers)))
            match_and_verify(str(db), pair_ids, conf, tmp / "pairs.txt")
        d = pycolmap.Database.open(str(db))
        try:
            id_name = {im.image_id: im.name for im in d.read_all_images()}
            pair_ids, tvgs = d.read_two_view_geometries()
            links: dict[str, int] = {}
            for pid, tvg in zip(pair_ids, tvgs, strict=True):
                a, b = pycolmap.pair_id_to_image_pair(int(pid))
                sa, sb = sorted((seq_of[id_name[a]], seq_of[id_name[b]]))
                if sa == sb:
                    continue
                n = len(tvg.inlier_matches) if _verified(tvg) else 0
                key = f"{sa}|{sb}"
                links[key] = max(links.get(key, 0), n)
        finally:
            d.close()
        return links
    finally:
        if work is None:
            shutil.rmtree(tmp, ignore_errors=True)


def _verified(tvg) -> bool:
    import pycolmap

    bad = {pycolmap.TwoViewGeometryConfiguration.UNDEFINED, pycolmap.TwoViewGeometryConfiguration.DEGENERATE,
           getattr(pycolmap.TwoViewGeometryConfiguration, "WATERMARK", None)}  # fmt: skip
    return tvg.config not in bad


def propose(sequences_dir, out_dir, *, template=None, keyframes: int = 6, min_inliers: int = 20,
            prefix: str = "scene", overwrite: bool = False, max_size: int = 1024, work=None) -> Proposal:  # fmt: skip
    """Group the sequences of ``sequences_dir`` into scenes and write ``out_dir/<scene>.yaml``."""
    sequences_dir = Path(sequences_dir).resolve()
    out_dir = Path(out_dir)
    seqs = find_sequences(sequences_dir)
    links = link_sequences(seqs, keyframes=keyframes, max_size=max_size, min_inliers=min_inliers, work=work)
    edges = [tuple(k.split("|")) for k, n in links.items() if n >= min_inliers]
    groups = _components(sorted(seqs), edges)
    base = {}
    inputs_dir = sequences_dir.parent
    if template is not None:
        t = _read_yaml(Path(template))
        if not isinstance(t, dict):
            raise RecipeError(f"{template}: a template must be a recipe mapping")
        base = {k: v for k, v in t.items() if k not in ("scenes", "scene", "sequences", "inputs", "format")}
        if "inputs" in t:
            ti = Path(t["inputs"])
            ti = (ti if ti.is_absolute() else Path(template).resolve().parent / ti).resolve()
            if sequences_dir.is_relative_to(ti):
                inputs_dir = ti
    else:
        base = {
            "location": {"crs": "TODO: projected CRS, e.g. EPSG:25832", "global_shift": "auto",
                         "vertical_datum": "TODO: e.g. DHHN2016"},
            "frames": {"size": [512, 1024]},
            "georef": {"preset": "none"},
        }  # fmt: skip
    out_dir.mkdir(parents=True, exist_ok=True)
    rel_inputs = os.path.relpath(inputs_dir, out_dir.resolve())
    result = Proposal({}, links=links)
    for k, g in enumerate(groups):
        scene = f"{prefix}{k + 1:02d}"
        entries = []
        for s in g:
            rel = str(seqs[s].relative_to(inputs_dir))
            result.sequences[s] = rel
            entries.append({"name": s, "video" if seqs[s].is_file() else "images": rel})
        recipe = {"format": 1, "scene": scene, "inputs": rel_inputs, **base, "sequences": entries}
        path = out_dir / f"{scene}.yaml"
        if path.exists() and not overwrite:
            raise InputError(f"{path}: exists (use --overwrite)")
        pairs = ", ".join(f"{a}-{b}: {links.get(f'{a}|{b}', 0)}" for i, a in enumerate(g) for b in g[i + 1:])
        header = (f"Proposed by 'uavid3d recipes propose {sequences_dir}': sequences linked by visual\n"
                  f"overlap (best verified keyframe matches: {pairs or 'single sequence'}).\n"
                  + ("Settings copied from " + str(template) if template else
                     "Fill in 'location' and 'georef' (GCPs, flight log, LiDAR) before building."))  # fmt: skip
        dump_recipe(recipe, path, header=header)
        result.scenes[scene] = g
        result.recipes.append(path)
    return result
