"""Feature matching for the sfm stage (and the recipe proposal): pairs, raw matches and
their geometric verification, the same bytes on every run.

Two matchers (``sfm.matcher``):

- ``exact`` (default): SIFT matches computed here, then COLMAP's geometric verification
  (``pycolmap.verify_matches``, seeded RANSAC). Written by hand because pycolmap 4.2.1's CPU
  matcher searches images of 512 or more features through a faiss IVF index, and that search
  is not repeatable (other raw matches in 7 of 8 runs of one flat-urban scene; see
  docs/conventions.md "Reproducible bytes"), while its exact brute-force matcher computes the
  distances in scalar integer loops (more than 5 min for one scene against 10-20 s). The rule
  is pycolmap 4.2.1's (checked against its matcher on 24 image pairs of up to 500 features,
  where it searches exactly: the same matches in 24 of 24): a descriptor's match is the one of
  the other image with the largest dot product if the angle between them, acos(dot / 512^2),
  is at most ``max_distance`` and below ``max_ratio`` times the angle to the second one (a tie
  is no match) and, with ``cross_check``, the same pair is found the other way round. The dot
  products come from float32 matrix products of the uint8 descriptors: every partial sum is
  an integer below 2^24 (128 * 255^2), so each one is exact whatever BLAS, thread count or
  block order computes it, and the matches are the same on every run (the angles are float64
  of exact integers: only a ratio within ~1e-15 of the threshold could fall otherwise on
  another machine's libm).
- ``colmap``: pycolmap's own matcher (``match_image_pairs`` / ``match_vocabtree``), faster on
  many cores, not repeatable at that size.

Pairs: the sequential list of the stage (``pairs.txt``) and, with a vocabulary tree, the
retrieval pairs COLMAP's vocab-tree pair generator proposes for every image (``retrieval_images``
nearest neighbours). A pair is matched once, smaller image id first.
"""

from __future__ import annotations

from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .common import BuildError, native_log

__all__ = ["MATCHERS", "match_task", "retrieval_pairs", "sift_matches", "image_ids", "write_matches",
           "match_and_verify", "verification_options"]

_SIFT_NORM_SQ = 512.0**2  # COLMAP's SIFT descriptors are scaled to L2 norm 512 before uint8
_ROWS = 256  # rows of the product matrix held at a time (5 MB for an image of 5000 features)


def verification_options(conf: dict):
    """COLMAP's matching and two-view geometry options from the stage's configuration."""
    import pycolmap

    vo = pycolmap.TwoViewGeometryOptions()
    vo.min_num_inliers = int(conf["min_num_inliers"])
    vo.ransac.max_error = float(conf["ransac_max_error"])
    vo.ransac.random_seed = int(conf["seed"])
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = int(conf["num_threads"])
    return mo, vo


def _column_top2(dot: np.ndarray, spare: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Largest and second-largest value of every column of ``dot`` (a power of two of rows;
    overwritten), by a pairwise tree over the rows: numpy's argmax down a column was half the
    cost of a pair, and no column index is needed (see :func:`sift_matches`). ``spare``: a
    buffer of half its rows."""
    hi, lo, m = dot, None, len(dot)
    while m > 1:
        h = m // 2
        top, bottom = hi[:h], hi[h:m]
        new = np.minimum(top, bottom, out=spare[:h] if lo is None else None)
        if lo is not None:
            np.maximum(new, lo[:h], out=new)
            np.maximum(new, lo[h:m], out=new)
        np.maximum(top, bottom, out=top)
        lo, m = new, h
    return hi[0], (lo[0] if lo is not None else np.full(dot.shape[1], -1.0, np.float32))


def _top2(d1: np.ndarray, d2: np.ndarray):
    """Over the dot products of the rows of ``d1`` with those of ``d2``: per row of ``d1`` the
    largest one's index, the largest and the second-largest; per row of ``d2`` the largest and
    the second-largest. Second-largest is over the multiset (a tie with the largest is its own
    second); -1 where there is none. One pass over the product, in blocks of rows."""
    n1, n2 = len(d1), len(d2)
    d2t = np.ascontiguousarray(d2.T)
    rows = (np.empty(n1, np.int64), np.empty(n1, np.float32), np.empty(n1, np.float32))
    col, col2 = np.full(n2, -1.0, np.float32), np.full(n2, -1.0, np.float32)
    size = 1 << (min(_ROWS, n1) - 1).bit_length()
    buf, spare = np.empty((size, n2), np.float32), np.empty((max(1, size // 2), n2), np.float32)
    for s in range(0, n1, _ROWS):
        r = min(_ROWS, n1 - s)
        dot = buf[:1 << (r - 1).bit_length()]  # padded to a power of two with -1 rows
        np.matmul(d1[s:s + r], d2t, out=dot[:r])
        dot[r:] = -1.0
        j, k = np.argmax(dot[:r], axis=1), np.arange(r)
        best = dot[k, j]
        rows[0][s:s + r], rows[1][s:s + r] = j, best
        dot[k, j] = -1.0
        rows[2][s:s + r] = dot[:r].max(axis=1)
        dot[k, j] = best
        b1, b2 = _column_top2(dot, spare)
        col2 = np.maximum(np.maximum(np.minimum(col, b1), col2), b2)  # merge two top-2s
        col = np.maximum(col, b1)
    return rows, (col, col2)


def _passes(dot_best, dot_second, max_ratio: float, max_distance: float) -> np.ndarray:
    # angles between the descriptors (COLMAP: acos of the dot product over 512^2), in float64
    angle = np.arccos(np.minimum(dot_best.astype(np.float64) / _SIFT_NORM_SQ, 1.0))
    angle2 = np.arccos(np.minimum(np.maximum(dot_second.astype(np.float64), 0.0) / _SIFT_NORM_SQ, 1.0))
    return (angle <= max_distance) & (angle < max_ratio * angle2)


def sift_matches(desc1: np.ndarray, desc2: np.ndarray, *, max_ratio: float = 0.8, max_distance: float = 0.7,
                 cross_check: bool = True) -> np.ndarray:  # fmt: skip
    """COLMAP's SIFT matching rule on exact dot products (module docstring): ``[m, 2]``
    uint32 indices into ``desc1`` and ``desc2`` (uint8, ``[n, 128]``), ordered by the first.

    The cross-check needs no index of the reverse direction: descriptor j of ``desc2``
    matches back to i exactly when its largest dot product is the one with i and passes the
    test, because a passing largest value is unique (a tie fails the ratio test)."""
    if len(desc1) == 0 or len(desc2) == 0:
        return np.zeros((0, 2), np.uint32)
    if desc1.dtype != np.uint8 or desc2.dtype != np.uint8:
        raise ValueError("sift_matches needs uint8 descriptors (exact dot products rely on it)")
    (j, best, second), (col, col2) = _top2(desc1.astype(np.float32), desc2.astype(np.float32))
    i1 = np.flatnonzero(_passes(best, second, max_ratio, max_distance))
    j1 = j[i1]
    if cross_check:
        back = (col[j1] == best[i1]) & _passes(col[j1], col2[j1], max_ratio, max_distance)
        i1, j1 = i1[back], j1[back]
    return np.stack([i1, j1], axis=1).astype(np.uint32)


def retrieval_pairs(db_path: str, vocab_path: str, *, num_images: int) -> list[tuple[int, int]]:
    """The image-id pairs COLMAP's vocabulary-tree pair generator proposes (no matching). It
    queries on one thread: on two, the same database and tree gave other pairs in 3 of 6 runs
    (flat-urban scene, 48 images, 240 pairs); on one, the same pairs in 26 of 26, also on a
    loaded machine. One query pass is a few seconds for a scene of 50 images."""
    import pycolmap

    if not Path(vocab_path).is_file():  # never let COLMAP fall back to a download
        raise BuildError(f"{vocab_path}: local vocabulary tree missing")
    vp = pycolmap.VocabTreePairingOptions()
    vp.vocab_tree_path = str(vocab_path)
    vp.num_images = int(num_images)
    vp.num_threads = 1
    db = pycolmap.Database.open(str(db_path))
    try:
        gen = pycolmap.VocabTreePairGenerator(vp, db)
        pairs = []
        while not gen.has_finished():
            pairs += [(int(a), int(b)) for a, b in gen.next()]
    finally:
        db.close()
    return pairs


class _Descriptors:
    """Float32 descriptors of the most recently used images (pairs come sorted by image)."""

    def __init__(self, db, size: int = 64):
        self.db, self.size, self.cache = db, size, OrderedDict()

    def __call__(self, image_id: int) -> np.ndarray:
        if image_id in self.cache:
            self.cache.move_to_end(image_id)
        else:
            self.cache[image_id] = np.ascontiguousarray(self.db.read_descriptors(image_id).data, dtype=np.uint8)
            if len(self.cache) > self.size:
                self.cache.popitem(last=False)
        return self.cache[image_id]


def image_ids(db_path) -> dict[str, int]:
    """Image name -> id of a COLMAP database."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        return {im.name: im.image_id for im in db.read_all_images()}
    finally:
        db.close()


def write_matches(db_path, pairs: list[tuple[int, int]], conf: dict) -> list[tuple[int, int]]:
    """Exact raw matches of every image-id pair written into the database (each pair once,
    smaller id first); returns those pairs in the order written."""
    import pycolmap
    from threadpoolctl import threadpool_limits

    pairs = sorted({(min(a, b), max(a, b)) for a, b in pairs if a != b})
    db = pycolmap.Database.open(str(db_path))
    try:
        desc = _Descriptors(db)
        threads = max(1, int(conf["num_threads"]))
        rule = {k: conf[k] for k in ("max_ratio", "max_distance", "cross_check")}
        chunk = 4 * threads
        # pairs run in threads (numpy releases the GIL), BLAS on one thread each; the database
        # is only touched here, in pair order
        with ThreadPoolExecutor(threads) as pool, threadpool_limits(1, user_api="blas"):
            for s in range(0, len(pairs), chunk):
                part = pairs[s:s + chunk]
                jobs = [pool.submit(sift_matches, desc(a), desc(b), **rule) for a, b in part]
                for (a, b), job in zip(part, jobs, strict=True):
                    db.write_matches(a, b, job.result())
    finally:
        db.close()
    return pairs


def match_and_verify(db_path: str, pairs: list[tuple[int, int]], conf: dict, pairs_file: Path) -> None:
    """:func:`write_matches`, then COLMAP's geometric verification of those pairs
    (``pairs_file``: the list it reads, written here)."""
    import pycolmap

    _, vo = verification_options(conf)
    pairs = write_matches(db_path, pairs, conf)
    names = {i: n for n, i in image_ids(db_path).items()}
    pairs_file.write_text("".join(f"{names[a]} {names[b]}\n" for a, b in pairs))
    pycolmap.verify_matches(str(db_path), str(pairs_file), vo)


def _names_to_ids(db_path: str, pairs_path: str) -> list[tuple[int, int]]:
    ids = image_ids(db_path)
    return [(ids[a], ids[b]) for a, b in (line.split() for line in Path(pairs_path).read_text().splitlines()
                                          if line.strip())]  # fmt: skip


def _exact(db_path: str, pairs_path: str, vocab_path: str | None, conf: dict) -> None:
    pairs = _names_to_ids(db_path, pairs_path)
    if vocab_path is not None:
        pairs += retrieval_pairs(db_path, vocab_path, num_images=int(conf["retrieval_images"]))
    match_and_verify(db_path, pairs, conf, Path(db_path).with_name("verified_pairs.txt"))


def _colmap(db_path: str, pairs_path: str, vocab_path: str | None, conf: dict) -> None:
    import pycolmap

    mo, vo = verification_options(conf)
    for k in ("max_ratio", "max_distance", "cross_check"):
        setattr(mo.sift, k, conf[k])
    po = pycolmap.ImportedPairingOptions()
    po.match_list_path = pairs_path
    pycolmap.match_image_pairs(db_path, matching_options=mo, pairing_options=po,
                               verification_options=vo, device=pycolmap.Device.cpu)  # fmt: skip
    if vocab_path is not None:
        if not Path(vocab_path).is_file():  # never let COLMAP fall back to a download
            raise BuildError(f"{vocab_path}: local vocabulary tree missing")
        vp = pycolmap.VocabTreePairingOptions()
        vp.vocab_tree_path = vocab_path
        vp.num_images = int(conf["retrieval_images"])
        vp.num_threads = int(conf["num_threads"])
        pycolmap.match_vocabtree(db_path, matching_options=mo, pairing_options=vp,
                                 verification_options=vo, device=pycolmap.Device.cpu)  # fmt: skip


MATCHERS = {"exact": _exact, "colmap": _colmap}


def match_task(db_path: str, pairs_path: str, vocab_path: str | None, conf: dict, log: str) -> int:
    """The match step (an executor task): the pairs of ``pairs_path`` (names) and, with
    ``vocab_path``, the retrieval pairs, matched and verified into ``db_path``; returns the
    number of verified pairs."""
    import pycolmap

    if conf["matcher"] not in MATCHERS:
        raise BuildError(f"sfm.matcher {conf['matcher']!r}: not one of {sorted(MATCHERS)}")
    with native_log(log):
        pycolmap.set_random_seed(int(conf["seed"]))
        MATCHERS[conf["matcher"]](db_path, pairs_path, vocab_path, conf)
    db = pycolmap.Database.open(db_path)
    n = db.num_verified_image_pairs()
    db.close()
    return int(n)
