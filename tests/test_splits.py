"""Split frame lists: derived from a UAVid-like folder tree, by scene; checks catch leaks and
missing frames; the CLI commands."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from uavid3d.cli.data import register
from uavid3d.data.fake import make_fake_dataset
from uavid3d.data.splits import (
    SYNTHETIC_SCENE_SPLITS,
    check_splits,
    make_scene_splits,
    make_uavid_splits,
    read_split,
    scan_uavid,
)
from uavid3d.errors import InputError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    # Sequences: alphaseq0, alphaseq1, betaseq0, betaseq1, gammaseq0, gammaseq1.
    make_fake_dataset(root, scenes=("alpha", "beta", "gamma"), sequences_per_scene=2,
                      frames_per_sequence=2, size=(8, 16), seed=0)  # fmt: skip
    return root


def _uavid(tmp_path, layout: dict[str, list[str]]) -> Path:
    for folder, seqs in layout.items():
        for s in seqs:
            (tmp_path / "uavid" / folder / s / "Images").mkdir(parents=True)
            (tmp_path / "uavid" / folder / s / "Images" / "000000.png").write_bytes(b"")
    return tmp_path / "uavid"


def _cli(argv):
    p = argparse.ArgumentParser()
    register(p.add_subparsers())
    args = p.parse_args(argv)
    return args.func(args)


def test_make_follows_uavid_folders(data, tmp_path):
    uavid = _uavid(tmp_path, {"train": ["alphaseq0", "alphaseq1", "betaseq0"],
                              "valid": ["gammaseq0", "gammaseq1"],
                              "test": ["betaseq1", "unusedseq"]})  # fmt: skip
    assert scan_uavid(uavid)["gammaseq0"] == "val"
    out = tmp_path / "splits"
    counts = make_uavid_splits(uavid, data, out)
    # beta mixes a train and a test sequence: the whole scene goes to test.
    assert counts == {"train": 4, "val": 4, "test": 4}
    assert {s for s, _ in read_split(out / "test_files.txt")} == {"beta"}
    readme = (out / "README.md").read_text()
    assert "`beta` holds betaseq0 (train), betaseq1 (test)" in readme and "splits check" in readme
    problems, notes = check_splits(out, data)
    assert problems == [], problems
    assert any("train: 4 frames in 1 scenes" in n for n in notes)
    assert _cli(["splits", "check", str(out), "--data", str(data)]) == 0


def test_make_refuses_unknown_and_duplicate_sequences(data, tmp_path):
    u1 = _uavid(tmp_path / "a", {"train": ["alphaseq0"], "test": ["alphaseq0"]})
    with pytest.raises(InputError, match="more than one split folder"):
        scan_uavid(u1)
    u2 = _uavid(tmp_path / "b", {"train": ["alphaseq0", "alphaseq1"]})
    with pytest.raises(InputError, match="in none of the UAVid split folders.*betaseq0"):
        make_uavid_splits(u2, data, tmp_path / "out")
    with pytest.raises(InputError, match="no train/, valid/ or test/"):
        scan_uavid(tmp_path)


def test_check_catches_leaks_and_missing_frames(data, tmp_path):
    d = tmp_path / "bad"
    d.mkdir()
    (d / "train_files.txt").write_text("alpha alphaseq0_000000\nbeta betaseq0_000000\n")
    (d / "test_files.txt").write_text("# comment\nbeta betaseq1_000000\nalpha alphaseq0_000000\n"
                                      "gamma gammaseq7_000000\n")  # fmt: skip
    problems, _ = check_splits(d, data)
    text = "\n".join(problems)
    assert "scenes in both train and test" in text and "'alpha', 'beta'" in text
    assert "alpha alphaseq0_000000 is in both train and test" in text
    assert "gammaseq7_000000 (not in the scene's frames)" in text
    assert _cli(["splits", "check", str(d), "--data", str(data)]) == 1
    # Without a dataset only the structure is checked.
    assert not any("missing" in p for p in check_splits(d)[0])


def test_read_split_rejects_malformed_lines(tmp_path):
    p = tmp_path / "x_files.txt"
    p.write_text("alpha alphaseq0_000000 extra\n")
    with pytest.raises(InputError, match=r"x_files.txt:1: expected"):
        read_split(p)
    p.write_text("alpha a_000000\nalpha a_000000\n")
    with pytest.raises(InputError, match="already listed on line 1"):
        read_split(p)
    p.write_text("../etc passwd\n")
    with pytest.raises(InputError, match="expected"):
        read_split(p)


def test_synthetic_scene_splits(tmp_path):
    scenes = tuple(SYNTHETIC_SCENE_SPLITS)
    assert set(scenes) == {"flat-urban", "hilly-mixed", "flat-shallow", "hilly-lake"}
    root = tmp_path / "synth"
    make_fake_dataset(root, scenes=scenes, frames_per_sequence=2, size=(8, 16))
    out = tmp_path / "synthetic"
    assert _cli(["splits", "synthetic", str(root), "--out", str(out)]) == 0
    assert check_splits(out, root)[0] == []
    for split in ("train", "val", "test"):
        got = {s for s, _ in read_split(out / f"{split}_files.txt")}
        assert got == {s for s, v in SYNTHETIC_SCENE_SPLITS.items() if v == split}
    # The default output is DATASET/splits, where the loader looks first.
    assert _cli(["splits", "synthetic", str(root)]) == 0
    from uavid3d.data import UAVid3D

    assert {s for s, _ in UAVid3D(root, split="test", kind="all").frames} == {"hilly-lake"}
    # The README's table is the code's assignment.
    readme = (REPO / "splits" / "synthetic" / "README.md").read_text()
    for scene, split in SYNTHETIC_SCENE_SPLITS.items():
        assert f"| {scene} | {split} |" in readme
    with pytest.raises(InputError, match="no split assigned"):
        make_scene_splits(root, {"flat-urban": "train"}, tmp_path / "o", title="t", command="c")


def test_shipped_split_folders_are_consistent():
    """Every shipped frame list passes the structural check (frames need the data: CI's demo)."""
    dirs = [p for p in (REPO / "splits").iterdir() if p.is_dir() and any(p.glob("*_files.txt"))]
    for d in dirs:
        assert check_splits(d)[0] == [], d
    for d in [p for p in (REPO / "splits").iterdir() if p.is_dir()]:
        assert (d / "README.md").is_file(), f"{d} needs a README.md"
