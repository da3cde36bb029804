"""``uavid3d perf matching``: the sfm stage's exact SIFT matcher (``builder/sfm_match``) next
to pycolmap's CPU matcher (faiss index), on the same image pairs in the same run: time per
pair and whether a second run of each gives the same matches.

The images are overlapping crops of one blob texture at the demo's frame size (384x768), with
SIFT capped at 4096 features (the synthetic recipes') and at 8192 (COLMAP's default, the UAVid
template's): thousands of features an image, where pycolmap's matcher goes through its
approximate index."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from .core import benchmark

__all__ = ["sift_database", "bench_matching"]


def sift_database(out: Path, n_images: int = 6, size=(384, 768), max_features: int = 8192,
                  seed: int = 0) -> tuple[Path, list[str]]:  # fmt: skip
    """A COLMAP database of ``n_images`` overlapping texture crops (each shifted by 5 % of the
    frame from the last), SIFT-extracted; returns (database, image names)."""
    import cv2
    import pycolmap

    from ..builder.common import native_log

    h, w = size
    dy, dx = h // 20, w // 20
    rng = np.random.default_rng(seed)
    cells = rng.integers(0, 255, ((h + dy * n_images) // 4 + 2, (w + dx * n_images) // 4 + 2), dtype=np.uint8)
    base = cv2.resize(cells, None, fx=4, fy=4, interpolation=cv2.INTER_CUBIC)
    (out / "img").mkdir(parents=True)
    names = [f"{i:02d}.png" for i in range(n_images)]
    for i, n in enumerate(names):
        cv2.imwrite(str(out / "img" / n), base[dy * i:dy * i + h, dx * i:dx * i + w])
    db = out / "db.db"
    with native_log(out / "colmap.log"):
        pycolmap.Database.open(str(db)).close()
        pycolmap.import_images(str(db), str(out / "img"), image_names=names)
        eo = pycolmap.FeatureExtractionOptions()
        eo.num_threads = 1
        eo.sift.max_num_features = max_features
        pycolmap.extract_features(str(db), str(out / "img"), image_names=names, extraction_options=eo,
                                  device=pycolmap.Device.cpu)  # fmt: skip
    return db, names


def _raw_matches(db: Path) -> dict:
    import pycolmap

    con = pycolmap.Database.open(str(db))
    try:
        ids, matches = con.read_all_matches()
        return {int(i): np.asarray(m) for i, m in zip(ids, matches, strict=True)}
    finally:
        con.close()


def _pycolmap_step(db: str, pairs_file: Path, log: Path) -> None:
    """pycolmap's own matching step on the pair list, raw matches only (its per-image index
    cache as in a build), one thread."""
    import pycolmap

    from ..builder.common import native_log

    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = 1
    mo.skip_geometric_verification = True
    po = pycolmap.ImportedPairingOptions()
    po.match_list_path = str(pairs_file)
    with native_log(log):
        pycolmap.match_image_pairs(db, matching_options=mo, pairing_options=po, device=pycolmap.Device.cpu)


def _exact_step(db: str) -> None:
    """The exact matcher's raw matches of every pair of the database's images (the sfm
    stage's own code, one thread), written into it."""
    from ..builder.sfm import _BASE
    from ..builder.sfm_match import image_ids, write_matches

    ids = sorted(image_ids(db).values())
    write_matches(db, [(a, b) for k, a in enumerate(ids) for b in ids[k + 1:]], dict(_BASE, num_threads=1))


def bench_matching(repeat: int, n_images: int = 6, size=(384, 768), max_features: int = 8192) -> dict:
    """CPU time per pair of each matcher's raw matching of every pair of ``n_images`` crops,
    ``repeat`` runs each (alternating), and the pairs whose matches differed between runs."""
    import time

    import pycolmap

    tmp = Path(tempfile.mkdtemp(prefix="uavid3d-perf-match-"))
    try:
        db, names = sift_database(tmp / "images", n_images, size, max_features)
        pairs = [(a, b) for k, a in enumerate(names) for b in names[k + 1:]]
        (tmp / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
        runs, times = {"exact": [], "pycolmap": []}, {"exact": [], "pycolmap": []}
        steps = {"exact": _exact_step, "pycolmap": lambda d: _pycolmap_step(d, tmp / "pairs.txt", tmp / "log")}
        for r in range(max(2, repeat)):  # two runs at least: the repeatability figure needs them
            for name, step in steps.items():
                run_db = tmp / f"{name}{r}.db"
                shutil.copyfile(db, run_db)
                t0 = time.process_time()  # all threads of the process: COLMAP's included
                step(str(run_db))
                times[name].append(time.process_time() - t0)
                runs[name].append(_raw_matches(run_db))
        con = pycolmap.Database.open(str(db))
        features = [int(con.num_keypoints_for_image(im.image_id)) for im in con.read_all_images()]
        con.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    per_pair = {k: float(np.median(v)) * 1e3 / len(pairs) for k, v in times.items()}

    def differing(name):  # pairs whose matches differ between any two runs
        first = runs[name][0]
        return sum(any(not np.array_equal(r.get(p), first[p]) for r in runs[name][1:]) for p in first)

    return {
        "image": f"{size[0]}x{size[1]}",
        "max_num_features": max_features,
        "pairs": len(pairs),
        "features_per_image": features,
        "exact_cpu_ms_per_pair": round(per_pair["exact"], 1),
        "pycolmap_cpu_ms_per_pair": round(per_pair["pycolmap"], 1),
        "ratio": round(per_pair["pycolmap"] / per_pair["exact"], 2),
        "exact_matches": int(sum(len(m) for m in runs["exact"][0].values())),
        "pycolmap_matches": int(sum(len(m) for m in runs["pycolmap"][0].values())),
        "runs": len(runs["exact"]),
        "exact_pairs_differing_between_runs": differing("exact"),
        "pycolmap_pairs_differing_between_runs": differing("pycolmap"),
    }


@benchmark("matching")
def _bench(repeat: int) -> dict:
    # the synthetic recipes' feature cap and COLMAP's default (the UAVid template's)
    return {f"max_features_{n}": bench_matching(max(2, min(repeat, 3)), max_features=n) for n in (4096, 8192)}
