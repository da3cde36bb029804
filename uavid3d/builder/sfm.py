"""Stage ``sfm``: COLMAP structure from motion with pycolmap.

Steps (each one a per-scene task on the executor; a resumed build skips finished steps):

1. **import + extract**: images go into the database in name order first, so image ids do not
   depend on which extraction thread finishes first (that order is what made two runs differ);
   SIFT with ``num_threads`` / ``max_image_size`` / ``max_num_features``.
2. **match**: sequential pairs *within* each sequence (``overlap``, plus COLMAP's quadratic
   overlap), written as a pair list. Loop closure and the links between the sequences of a
   scene come from retrieval with a **vocabulary tree built here** from the scene's own
   descriptors (``pycolmap.VisualIndex``) and COLMAP's vocab-tree pair generator. pycolmap's
   own loop detection without a local tree tries to download one and aborts the process
   offline, so the code never asks for it: without ``loop_closure`` there is no retrieval at
   all. The pairs are matched by ``sfm_match`` (``matcher``: exact SIFT matching with
   COLMAP's rule, repeatable to the byte, then COLMAP's geometric verification).
3. **map**: incremental (``incremental_mapping``) or global (``global_mapping``, GLOMAP) as the
   preset says; seeded; the largest model is kept, the others are reported in ``sfm.json``.
   With **pose priors** (the flight log's camera positions, a local Cartesian frame of the
   scene CRS), the incremental mapper reads them from the database (``use_prior_position``:
   each global adjustment is aligned onto them and held by them, robust loss); the global
   mapper has no prior term, so its kept model is aligned onto the priors and adjusted with
   pycolmap's pose-prior bundle adjuster afterwards. The model is then in that frame (metric,
   z up) instead of COLMAP's arbitrary one; the priors' weak GPS sigma leaves the shape to the
   tie points and keeps a long pass from wandering off the flown track.
4. **undistort** (self-calibrated cameras only): ``undistort_images``, then resize to the
   output size with K and the keypoints scaled, so the model is PINHOLE at ``frames.size``.

Outputs: ``model/`` (COLMAP binary, local SfM frame, PINHOLE at the output size;
``model_distorted/`` holds the self-calibrated one before undistortion),
``database.db``, ``images/`` (only when undistorted here; otherwise the frames stage's images
are the model's), ``sfm.json``. COLMAP's log goes to the build's ``logs/`` folder.

Determinism: SIFT and the exact matcher are deterministic per image/pair; RANSAC and the mapper are
seeded and the mapper runs on ``mapper_threads`` (1 by default: Ceres with several threads
was not bitwise repeatable in our runs).

Resume: a killed step restarts from its beginning, never from what it left half done. Each
step works in a hidden attempt folder (``.attempt-<pid>-<token>``: a copy of ``database.db``,
or a new one for extraction, and its other outputs); only when the step has finished do its
files replace the stage's (``os.replace``, the database last) and its ``.done-<step>`` marker
is written. A restarted build removes the attempt folders of killed runs. (Matching resumed
on a half-matched database skips the pairs already there, so RANSAC draws other samples for
the rest than an uninterrupted run: another model, 21.7 m off on a flat-urban scene.) The
attempt folder is new per run, so a task of a killed build still running on a Dask worker
never writes into the files of the run that resumes it.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from pathlib import Path

import numpy as np

from ..store import atomic_write_bytes, atomic_write_json
from .common import BuildError, colmap_reconstruction_stats, native_log
from .sfm_match import match_task
from .sfm_priors import prior_bundle_adjustment, write_priors
from .sfm_undistort import undistort_task

__all__ = ["PRESETS", "confs", "main", "sequential_pairs", "build_vocab_tree"]

_BASE = {
    "mapper": "incremental",
    "overlap": 10,
    "quadratic_overlap": True,
    "loop_closure": False,
    "retrieval_images": 20,
    "num_threads": 2,  # extraction and matching
    "mapper_threads": 1,
    "max_image_size": 1600,
    "max_num_features": 8192,
    "first_octave": -1,
    # Affine-adapted SIFT: what links views of one place seen from other headings (an orbit vs a
    # forward pass: 4-10x the verified matches between sequences in our tests), at ~1.5x the cost.
    "estimate_affine_shape": False,
    "camera_model": "SIMPLE_RADIAL",  # for self-calibration
    "camera_mode": "single",
    # Matching (sfm_match): "exact" is repeatable to the byte, "colmap" is pycolmap's faiss
    # matcher (faster on many cores, other matches on every run above 512 features an image).
    "matcher": "exact",
    "max_ratio": 0.8,  # COLMAP's SIFT matching rule (its defaults)
    "max_distance": 0.7,
    "cross_check": True,
    "min_num_inliers": 15,
    "ransac_max_error": 4.0,
    "seed": 0,
    "vocab_words": 4096,
    # Camera-position priors in the mapping (module docstring, step 3): "auto" uses the flight
    # log where the recipe has one, "flightlog" requires it, "none" maps without.
    "pose_priors": "auto",
    "prior_sigma_m": [3.0, 3.0, 10.0],  # x, y, z std of a prior (GPS: metres, heights worse)
    "prior_ransac_m": 6.0,  # the model's Sim3 onto the priors before the prior-held adjustment
}
PRESETS = {
    "sequential-incremental": {**_BASE},
    "sequential-incremental-loops": {**_BASE, "loop_closure": True},
    # UAV scenes made of several oblique sequences (the default of the recipes).
    "oblique": {**_BASE, "loop_closure": True, "estimate_affine_shape": True},
    "oblique-global": {**_BASE, "loop_closure": True, "estimate_affine_shape": True, "mapper": "global"},
    "sequential-global": {**_BASE, "mapper": "global", "loop_closure": True},
    # Fewer, coarser features: tiny images and tests.
    "fast": {**_BASE, "first_octave": 0, "max_num_features": 4096, "overlap": 6, "loop_closure": True,
             "estimate_affine_shape": True},
}
confs = PRESETS


def resolve_conf(preset: str, overrides: dict | None = None) -> dict:
    conf = dict(PRESETS[preset])
    for k, v in (overrides or {}).items():
        if v is not None and k != "preset":
            conf[k] = v
    return conf


def sequential_pairs(names_by_seq: dict[str, list[str]], overlap: int, quadratic: bool) -> list[tuple[str, str]]:
    """Pairs of each image with its ``overlap`` successors in its sequence (and the 2^k-th
    successors when ``quadratic``), never across sequences."""
    pairs = []
    for names in names_by_seq.values():
        n = len(names)
        for i in range(n):
            ks = set(range(1, overlap + 1))
            if quadratic:
                ks |= {2**k for k in range(overlap) if 2**k < n}
            for k in sorted(ks):
                if i + k < n:
                    pairs.append((names[i], names[i + k]))
    return pairs


def build_vocab_tree(database: Path, out: Path, *, words: int, seed: int) -> Path:
    """A vocabulary tree from the database's own descriptors (a deterministic subsample), so
    retrieval never needs a downloaded one. faiss k-means wants ~40 training points per word;
    more only costs time (200k descriptors x 100 iterations took 7 minutes here).

    One thread: faiss k-means on two threads gave another tree in 4 of 12 builds from the same
    database on a loaded machine (one thread: 12 of 12 the same), and another tree proposes other
    pairs, so another model (the rare SfM differences between identical builds, e.g. a pair
    matched with 0 instead of 79 matches). It costs ~2 s on a 48-frame scene."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        images = sorted(db.read_all_images(), key=lambda im: im.image_id)
        descs = [np.asarray(db.read_descriptors(im.image_id).data) for im in images]
    finally:
        db.close()
    allf = np.concatenate([d for d in descs if len(d)]).astype(np.float32)
    # k-means cost grows with words^2 (training set ~ words): ~8 words per image is plenty for
    # a scene's own retrieval, and the cap keeps a 1000-image scene at about a minute.
    words = int(np.clip(8 * len(images), 64, min(words, max(64, len(allf) // 40))))
    rng = np.random.default_rng(seed)
    n_train = 40 * words
    if len(allf) > n_train:
        allf = allf[np.sort(rng.choice(len(allf), n_train, replace=False))]
    pycolmap.set_random_seed(seed)  # the tree's k-means and embedding draw from COLMAP's PRNG
    index = pycolmap.VisualIndex.create(128, 64)
    bo = pycolmap.VisualIndex.BuildOptions()
    bo.num_visual_words = words
    bo.num_iterations = 25
    bo.num_rounds = 1
    bo.num_threads = 1
    index.build(bo, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, allf))
    index.write(str(out))
    return out


# -- tasks -----------------------------------------------------------------------------------
def _extract_task(db_path: str, image_dir: str, groups: list[dict], conf: dict, log: str) -> int:
    import pycolmap

    with native_log(log):
        if not Path(db_path).exists():
            pycolmap.Database.open(db_path).close()
        db = pycolmap.Database.open(db_path)
        have = {im.name for im in db.read_all_images()}
        db.close()
        eo = pycolmap.FeatureExtractionOptions()
        eo.num_threads = int(conf["num_threads"])
        eo.max_image_size = int(conf["max_image_size"])
        eo.sift.max_num_features = int(conf["max_num_features"])
        eo.sift.first_octave = int(conf["first_octave"])
        eo.sift.estimate_affine_shape = bool(conf["estimate_affine_shape"])
        for g in groups:
            ro = pycolmap.ImageReaderOptions()
            ro.camera_model = g["model"]
            if g["params"] is not None:
                ro.camera_params = ",".join(repr(float(p)) for p in g["params"])
            todo = [n for n in g["names"] if n not in have]
            if todo:  # import first: ids in name order, whatever the thread timing
                pycolmap.import_images(db_path, image_dir, camera_mode=pycolmap.CameraMode.SINGLE,
                                       image_names=todo, options=ro)  # fmt: skip
            pycolmap.extract_features(db_path, image_dir, image_names=g["names"],
                                      camera_mode=pycolmap.CameraMode.SINGLE, reader_options=ro,
                                      extraction_options=eo, device=pycolmap.Device.cpu)  # fmt: skip
    db = pycolmap.Database.open(db_path)
    n = db.num_images()
    missing = [im.name for im in db.read_all_images() if db.num_keypoints_for_image(im.image_id) == 0]
    db.close()
    if missing:
        raise BuildError(f"{db_path}: no features for {len(missing)} images, e.g. {missing[0]} (see {log})")
    return n


def _map_task(db_path: str, image_dir: str, models_dir: str, conf: dict, refine_intrinsics: bool, log: str,
              keep_as: str = "model", priors: dict | None = None) -> dict:  # fmt: skip
    """Map the database's matches; ``priors``: ``{image name: [x, y, z]}`` camera positions
    (Cartesian, metres) or None. The database is the step's own copy, so the priors written
    into it never reach the stage's."""
    import pycolmap

    shutil.rmtree(models_dir, ignore_errors=True)
    Path(models_dir).mkdir(parents=True)
    sigma = np.asarray(conf["prior_sigma_m"], dtype=np.float64)
    is_global = conf["mapper"] == "global"
    if priors and not is_global:
        # Only the incremental mapper reads them; the global one gets the database it always
        # had, and the priors after it (prior_bundle_adjustment).
        write_priors(db_path, priors, sigma)
    with native_log(log):
        pycolmap.set_random_seed(int(conf["seed"]))
        if is_global:
            opts = pycolmap.GlobalPipelineOptions()
            opts.num_threads = int(conf["mapper_threads"])
            opts.random_seed = int(conf["seed"])
            # The mapper's own options default to all cores and a seed from the clock (-1): the
            # global positioning starts from random positions, so an unseeded run can (rarely)
            # land in another optimum; seeded and on the pipeline's threads, a rerun is exact.
            opts.mapper.num_threads = int(conf["mapper_threads"])
            opts.mapper.random_seed = int(conf["seed"])
            opts.mapper.global_positioning.random_seed = int(conf["seed"])
            opts.mapper.retriangulation.random_seed = int(conf["seed"])
            opts.min_num_matches = int(conf["min_num_inliers"])
            opts.mapper.global_positioning.use_gpu = False
            opts.mapper.bundle_adjustment.ceres.use_gpu = False
            if not refine_intrinsics:
                opts.mapper.bundle_adjustment.refine_focal_length = False
                opts.mapper.bundle_adjustment.refine_extra_params = False
            recs = pycolmap.global_mapping(db_path, image_dir, models_dir, options=opts)
        else:
            opts = pycolmap.IncrementalPipelineOptions()
            opts.num_threads = int(conf["mapper_threads"])
            opts.random_seed = int(conf["seed"])
            opts.min_num_matches = int(conf["min_num_inliers"])
            opts.extract_colors = True
            if priors:
                opts.use_prior_position = True
                opts.use_robust_loss_on_prior_position = True  # a GPS jump must not bend the model
            if not refine_intrinsics:
                opts.ba_refine_focal_length = False
                opts.ba_refine_extra_params = False
                opts.ba_refine_principal_point = False
            recs = pycolmap.incremental_mapping(db_path, image_dir, models_dir, options=opts)
    if not recs:
        raise BuildError(f"COLMAP reconstructed no model from the matches (see {log})")
    # Largest model first; ties by id, so the choice is deterministic.
    order = sorted(recs, key=lambda k: (-recs[k].num_reg_images(), k))
    best = order[0]
    held = None
    if priors and is_global:
        with native_log(log):
            held = prior_bundle_adjustment(recs[best], priors, sigma, float(conf["prior_ransac_m"]),
                                           refine_intrinsics=refine_intrinsics)  # fmt: skip
    keep = Path(models_dir).parent / keep_as
    shutil.rmtree(keep, ignore_errors=True)
    keep.mkdir()
    recs[best].write_binary(str(keep))
    report = [{"id": int(k), **colmap_reconstruction_stats(recs[k]), "kept": k == best} for k in order]
    shutil.rmtree(models_dir)
    out = {"models": report}
    if priors:
        out["pose_priors"] = {"frames": len(priors), "sigma_m": sigma.tolist(),
                              "mapper": "global, then the pose-prior bundle adjuster" if is_global
                              else "incremental (use_prior_position)", **(held or {})}  # fmt: skip
    return out


# -- the stage -------------------------------------------------------------------------------
def _camera_groups(info: dict, conf: dict) -> tuple[dict[str, list[str]], list[dict], bool]:
    """(image names by sequence, camera groups, calibrated): one camera per distinct
    intrinsics (calibrated) or per scene/sequence (self-calibrated)."""
    names_by_seq: dict[str, list[str]] = {}
    for f in info["frames"]:
        names_by_seq.setdefault(f["sequence"], []).append(str(Path(f["image"]).relative_to("images")))
    seqs = info["sequences"]
    calibrated = all(s["calibrated"] for s in seqs.values())
    if any(s["calibrated"] for s in seqs.values()) and not calibrated:
        raise ValueError("mixing calibrated and self-calibrated sequences in one scene is not supported")
    groups: list[dict] = []
    for name, names in names_by_seq.items():
        s = seqs[name]
        if calibrated:
            key = ("PINHOLE", tuple(s["camera"]["params"]))
        else:
            key = (conf["camera_model"], name if conf["camera_mode"] == "per_sequence" else None)
        g = next((g for g in groups if g["key"] == key), None)
        if g is None:
            g = {"key": key, "model": key[0], "params": list(key[1]) if calibrated else None, "names": []}
            groups.append(g)
        g["names"] += names
    for g in groups:
        g.pop("key")
    return names_by_seq, groups, calibrated


class _Steps:
    """Finished steps are marked by ``out/.done-<step>`` files (hidden: not stage outputs); a
    step runs in ``self.attempt``, a hidden folder of this run (see the module docstring)."""

    def __init__(self, out: Path, tick):
        self.out, self.tick = out, tick
        for old in out.glob(".attempt-*"):  # left by killed runs: never resumed from
            shutil.rmtree(old) if old.is_dir() else old.unlink()
        self.attempt = out / f".attempt-{os.getpid()}-{secrets.token_hex(4)}"

    def run(self, name: str, fn) -> None:
        if not (self.out / f".done-{name}").exists():
            self.attempt.mkdir(exist_ok=True)
            fn()
            atomic_write_bytes(self.out / f".done-{name}", b"")
        self.tick()

    def on_db(self, name: str, fn, *, fresh: bool = False, keep: bool = True, results=()) -> None:
        """Step ``name``: ``fn(db)`` on a copy of ``database.db`` in the attempt folder (a new
        database when ``fresh``). When it returns, the attempt's ``results`` (names) replace
        the stage's, then the database does when ``keep`` (read-only steps drop their copy)."""

        def step():
            work = self.attempt / DATABASE
            _drop_db(work)
            if not fresh:
                _settle(self.out / DATABASE)
                shutil.copyfile(self.out / DATABASE, work)
            fn(str(work))
            for r in results:
                _replace(self.attempt / r, self.out / r)
            if keep:
                _settle(work)
                os.replace(work, self.out / DATABASE)
            _drop_db(work)

        self.run(name, step)

    def clear(self) -> None:
        shutil.rmtree(self.attempt, ignore_errors=True)
        for p in self.out.glob(".done-*"):
            p.unlink()


DATABASE = "database.db"
_SIDECARS = ("-wal", "-shm", "-journal")


def _drop_db(db: Path) -> None:
    for p in (db, *(db.with_name(db.name + s) for s in _SIDECARS)):
        p.unlink(missing_ok=True)


def _settle(db: Path) -> None:
    """Fold SQLite's write-ahead log into the file (COLMAP's database runs in WAL mode), so
    that the file alone holds the step's work before it is moved."""
    import sqlite3

    side = [db.with_name(db.name + s) for s in _SIDECARS]
    if any(p.exists() for p in side):
        con = sqlite3.connect(db)
        try:
            con.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()
        finally:
            con.close()  # the last connection's close removes the log and the shared memory
    left = [p.name for p in side if p.exists()]
    if left:
        raise BuildError(f"{db}: SQLite left {', '.join(left)} beside the database; cannot move it into place")


def _replace(src: Path, dst: Path) -> None:
    """``src`` (a file or a folder) in place of ``dst``."""
    if dst.is_dir() and not dst.is_symlink():
        shutil.rmtree(dst)
    os.replace(src, dst)


def _match(executor, work: Path, db: str, names_by_seq: dict, conf: dict, log: str) -> None:
    """Pairs, vocabulary tree and matches, all in the attempt folder ``work``."""
    pairs = sequential_pairs(names_by_seq, int(conf["overlap"]), bool(conf["quadratic_overlap"]))
    atomic_write_bytes(work / "pairs.txt", "".join(f"{a} {b}\n" for a, b in pairs).encode())
    vocab = None
    if conf["loop_closure"]:
        vocab = work / "vocab_tree.bin"
        with native_log(log):
            build_vocab_tree(Path(db), vocab, words=int(conf["vocab_words"]), seed=int(conf["seed"]))
        vocab = str(vocab)
    executor.run(match_task, db, str(work / "pairs.txt"), vocab, conf, log)


def _summary(out: Path, conf: dict, names_by_seq: dict, calibrated: bool, distorted) -> dict:
    import pycolmap

    report = json.loads((out / "models.json").read_text())
    rec = pycolmap.Reconstruction(str(out / "model"))
    registered = {rec.images[i].name for i in rec.reg_image_ids()}
    all_names = [n for ns in names_by_seq.values() for n in ns]
    return {
        "conf": conf,
        "images": len(all_names),
        "registered": len(registered),
        "registered_fraction": len(registered) / max(1, len(all_names)),
        "unregistered": sorted(set(all_names) - registered),
        "models": report["models"],
        "kept": colmap_reconstruction_stats(rec),
        "image_dir": "sfm" if not calibrated else "frames",
        "distorted_cameras": distorted,
        "image_camera": {rec.images[i].name: int(rec.images[i].camera_id) for i in sorted(rec.images)},
        "pose_priors": report.get("pose_priors"),
    }


def main(conf: dict, frames_dir: Path, out: Path, overwrite: bool = False, *, executor=None,
         checkpoint=None, log_dir: Path | None = None, priors: dict | None = None) -> Path:  # fmt: skip
    """Reconstruct the frames of ``frames_dir`` (a ``frames`` stage output) into ``out``;
    returns ``out/model``. ``priors``: camera positions ``{image name: [x, y, z]}`` (a local
    Cartesian frame, metres) for the mapper, or None. Finished steps are skipped unless
    ``overwrite``."""
    from .executor import LocalExecutor
    from .frames import read_frames_json

    executor = executor or LocalExecutor()
    out, frames_dir = Path(out), Path(frames_dir)
    if overwrite:
        for p in list(out.iterdir()) if out.exists() else []:
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    steps = _Steps(out, checkpoint or (lambda: None))
    if (out / "sfm.json").exists():
        steps.clear()
        return out / "model"
    log = str(Path(log_dir or out) / "colmap.log")
    info = read_frames_json(frames_dir)
    image_dir = str(frames_dir / "images")
    names_by_seq, groups, calibrated = _camera_groups(info, conf)
    a = steps.attempt
    steps.on_db("extract", lambda db: executor.run(_extract_task, db, image_dir, groups, conf, log), fresh=True)
    steps.on_db("match", lambda db: _match(executor, a, db, names_by_seq, conf, log),
                results=("pairs.txt", "vocab_tree.bin") if conf["loop_closure"] else ("pairs.txt",))  # fmt: skip
    # Self-calibrated models are undistorted afterwards: keep the raw one beside.
    kept = "model" if calibrated else "model_distorted"
    steps.on_db("map", lambda db: atomic_write_json(a / "models.json", executor.run(
        _map_task, db, image_dir, str(a / "_models"), conf, not calibrated, log, kept, priors)),
        keep=False, results=(kept, "models.json"))  # fmt: skip
    distorted = None
    if not calibrated:
        steps.run("undistort", lambda: _undistort(executor, out, a, image_dir, tuple(info["size"]), log))
        distorted = json.loads((out / "distorted_cameras.json").read_text())["distorted_cameras"]
    summary = _summary(out, conf, names_by_seq, calibrated, distorted)
    atomic_write_json(out / "sfm.json", summary)
    steps.clear()
    return out / "model"


def _undistort(executor, out: Path, work: Path, image_dir: str, out_hw, log: str) -> None:
    """The undistort step: images and model written in the attempt folder, then moved."""
    res = executor.run(undistort_task, str(out / "model_distorted"), image_dir, str(work), out_hw, log)
    atomic_write_json(work / "distorted_cameras.json", res)
    for r in ("images", "model", "distorted_cameras.json"):
        _replace(work / r, out / r)
