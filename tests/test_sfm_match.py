"""The exact SIFT matcher of the sfm stage (uavid3d.builder.sfm_match): COLMAP's rule, checked
against an independent integer reference and against pycolmap's own matcher where that one
searches exactly, and the whole match step repeatable to the byte at a size where pycolmap's
matcher is not."""

from __future__ import annotations

import hashlib
import math
import sqlite3

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uavid3d.builder import sfm_match
from uavid3d.builder.sfm import _BASE, build_vocab_tree
from uavid3d.builder.sfm_match import match_task, sift_matches


def reference(d1, d2, ratio, max_distance, cross_check):
    """The rule written out with Python integers and math.acos, one descriptor at a time."""

    def one_way(a, b):
        out = []
        for x in a if len(b) else []:
            dots = [sum(int(p) * int(q) for p, q in zip(x, y, strict=True)) for y in b]
            best = max(range(len(dots)), key=lambda j: (dots[j], -j))  # first of the largest
            rest = sorted(dots, reverse=True)
            second = rest[1] if len(rest) > 1 else 0
            ang = math.acos(min(dots[best] / 512**2, 1.0))
            ang2 = math.acos(min(max(second, 0) / 512**2, 1.0))
            out.append(best if ang <= max_distance and ang < ratio * ang2 else -1)
        return out

    if len(d1) == 0 or len(d2) == 0:
        return []
    m12 = one_way(d1, d2)
    m21 = one_way(d2, d1) if cross_check else None
    return [(i, j) for i, j in enumerate(m12) if j >= 0 and (m21 is None or m21[j] == i)]


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_matches_follow_colmaps_rule_exactly(data):
    """Random descriptors of few distinct values (ties are common) and blocks of a few rows,
    so the block merge of the column direction is exercised: the same matches as the
    reference, in the same order."""
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    n1, n2 = data.draw(st.integers(0, 25)), data.draw(st.integers(0, 25))
    top = data.draw(st.sampled_from([1, 3, 255]))
    d1 = rng.integers(0, top + 1, (n1, 128), dtype=np.uint8)
    d2 = rng.integers(0, top + 1, (n2, 128), dtype=np.uint8)
    if n1 and n2 and data.draw(st.booleans()):  # plant near-copies: real matches
        k = min(n1, n2)
        d2[:k] = np.clip(d1[:k].astype(int) + rng.integers(-1, 2, (k, 128)), 0, top).astype(np.uint8)
    ratio = data.draw(st.sampled_from([0.8, 0.95, 1.0]))
    max_distance = data.draw(st.sampled_from([0.7, 1.6]))
    cross = data.draw(st.booleans())
    old = sfm_match._ROWS
    sfm_match._ROWS = data.draw(st.integers(1, 8))
    try:
        got = sift_matches(d1, d2, max_ratio=ratio, max_distance=max_distance, cross_check=cross)
    finally:
        sfm_match._ROWS = old
    assert got.dtype == np.uint32 and got.shape[1] == 2
    assert [tuple(map(int, r)) for r in got] == reference(d1, d2, ratio, max_distance, cross)


def _sift_db(tmp_path, n_images, size, max_features, cell):
    """Overlapping crops of one texture (random values on ``cell``-pixel cells, smoothly
    interpolated: blobs that SIFT finds), imported and SIFT-extracted into a COLMAP database."""
    import pycolmap

    rng = np.random.default_rng(3)
    h, w = size
    small = rng.integers(0, 255, ((h + 30 * n_images) // cell + 2, (w + 40 * n_images) // cell + 2), dtype=np.uint8)
    base = cv2.resize(small, None, fx=cell, fy=cell, interpolation=cv2.INTER_CUBIC)
    img = tmp_path / "img"
    img.mkdir()
    for i in range(n_images):
        cv2.imwrite(str(img / f"f{i}.png"), base[30 * i:30 * i + h, 40 * i:40 * i + w])
    db = tmp_path / "db.db"
    pycolmap.Database.open(str(db)).close()
    names = sorted(p.name for p in img.glob("*.png"))
    pycolmap.import_images(str(db), str(img), image_names=names)
    eo = pycolmap.FeatureExtractionOptions()
    eo.sift.max_num_features = max_features
    eo.num_threads = 2
    pycolmap.extract_features(str(db), str(img), image_names=names, extraction_options=eo, device=pycolmap.Device.cpu)
    return db, names


def test_matches_equal_pycolmaps_where_it_searches_exactly(tmp_path):
    """pycolmap searches exactly (a flat index) for images of fewer than 512 features: there,
    its matches and ours are the same arrays, pair for pair."""
    import pycolmap

    db_path, _ = _sift_db(tmp_path, 4, (200, 260), 2000, cell=8)
    db = pycolmap.Database.open(str(db_path))
    desc = {im.image_id: db.read_descriptors(im.image_id) for im in db.read_all_images()}
    db.close()
    assert all(100 < len(d.data) < 512 for d in desc.values()), [len(d.data) for d in desc.values()]
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = 1
    total = 0
    for a in desc:
        for b in desc:
            if a < b:
                theirs = np.asarray(pycolmap.FeatureMatcher.create(mo, pycolmap.Device.cpu).match(None, desc[a], None, desc[b]))
                ours = sift_matches(np.asarray(desc[a].data), np.asarray(desc[b].data))
                assert np.array_equal(ours, theirs), (a, b, len(ours), len(theirs))
                total += len(ours)
    assert total > 50  # the crops overlap: real matches were compared, not empty sets


def _tables(db) -> tuple[str, str]:
    con = sqlite3.connect(db)
    try:
        return tuple(hashlib.sha256(repr(con.execute(f"select * from {t} order by pair_id").fetchall()).encode()).hexdigest()
                     for t in ("matches", "two_view_geometries"))  # fmt: skip
    finally:
        con.close()


@pytest.mark.slow
def test_match_step_is_repeatable_at_many_features(tmp_path):
    """Images of 1000+ features (where pycolmap's matcher goes through its approximate,
    unrepeatable index), sequential pairs plus vocabulary-tree retrieval: three runs of the
    match step, on two threads and on one, give the same matches and two-view geometries."""
    import shutil

    import pycolmap

    db, names = _sift_db(tmp_path, 6, (300, 400), 3000, cell=4)
    con = pycolmap.Database.open(str(db))
    counts = [con.num_keypoints_for_image(im.image_id) for im in con.read_all_images()]
    con.close()
    assert min(counts) >= 1000
    build_vocab_tree(db, tmp_path / "tree.bin", words=256, seed=0)
    (tmp_path / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in zip(names, names[1:], strict=False)))
    seen, verified = set(), set()
    for k, threads in enumerate((2, 2, 1)):
        run = tmp_path / f"run{k}"
        run.mkdir()
        shutil.copyfile(db, run / "db.db")
        conf = dict(_BASE, retrieval_images=3, num_threads=threads)
        verified.add(match_task(str(run / "db.db"), str(tmp_path / "pairs.txt"), str(tmp_path / "tree.bin"), conf,
                                str(run / "log.txt")))  # fmt: skip
        seen.add(_tables(run / "db.db"))
    assert len(seen) == 1, "the match step gave other bytes on another run"
    (n,) = verified
    assert n > len(names) - 1  # retrieval added verified pairs beyond the sequential ones
