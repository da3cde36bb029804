"""Untrusted HDF5 submissions and bounded decompression: external storage, links, virtual
datasets and wrong types refused; a deflate chunk bomb refused unread with bounded memory (peak
measured in a child process); folder files with several hard links refused."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import h5py
import numpy as np
import yaml
from submission_support import META, H, W
from submission_support import check_refused as _check

from uavid3d.bench.submission import validate
from uavid3d.bench.submission_format import write_submission


def test_hdf5_external_storage_pointing_at_gt_refused(gt, preds, tmp_path, frames):
    gt_file = gt / "alpha" / "depth" / f"{frames[0]}.npy"
    with open(gt_file, "rb") as f:
        np.lib.format.read_magic(f)
        np.lib.format.read_array_header_1_0(f)
        offset = f.tell()
    sub = tmp_path / "ext.h5"
    write_submission(sub, {f: preds[f] for f in frames[1:]}, META)
    with h5py.File(sub, "a") as f:
        f.create_dataset(frames[0], (H, W), "<f4", external=[(str(gt_file), offset, H * W * 4)])
        # The attack is real: reading this dataset yields the ground truth itself.
        assert np.array_equal(f[frames[0]][()], np.load(gt_file))
    rep = validate(sub, gt)
    _check(rep, f"/{frames[0]}: external storage (data kept in another file) refused",
           f"1 of 4 frames have no prediction: alpha/{frames[0]}")


def test_hdf5_links_virtual_groups_and_types_refused(gt, preds, tmp_path, frames):
    sub = tmp_path / "links.h5"
    write_submission(sub, {f: preds[f] for f in frames[3:]}, META)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as o:
        o["x"] = preds[frames[0]]
    with h5py.File(sub, "a") as f:
        f[frames[0]] = h5py.ExternalLink(str(other), "/x")
        f[frames[1]] = h5py.SoftLink(f"/{frames[3]}")
        layout = h5py.VirtualLayout((H, W), "<f4")
        layout[:] = h5py.VirtualSource(str(other), "x", shape=(H, W))
        f.create_virtual_dataset(frames[2], layout)
        f.create_group("predictions")
        f.create_dataset("notes", data=np.array([b"x"], dtype=h5py.string_dtype()))
    rep = validate(sub, gt)
    _check(rep, f"/{frames[0]}: external link", f"/{frames[1]}: soft link",
           f"/{frames[2]}: virtual dataset", "/predictions: groups", "/notes")


def test_hdf5_wrong_types_and_bad_yaml_storage(gt, preds, tmp_path, frames):
    sub = tmp_path / "types.h5"
    with h5py.File(sub, "w") as f:
        f["submission.yaml"] = np.array(yaml.safe_dump(META).encode(), dtype=h5py.string_dtype())
        f[frames[0]] = preds[frames[0]].astype(np.float64)
        f[frames[1]] = preds[frames[1]][:10]
        f.create_dataset(frames[2], data=preds[frames[2]], compression="gzip")  # allowed filter
        f[frames[3]] = preds[frames[3]]
    rep = validate(sub, gt)
    _check(rep, "/submission.yaml: must be a 1-D uint8 dataset", f"/{frames[0]}: HDF5 type class",
           f"/{frames[1]}: shape (10, {W}) refused")
    assert rep.valid == 2
    (tmp_path / "fake.h5").write_bytes(b"not hdf5 at all")
    _check(validate(tmp_path / "fake.h5", gt), "not an HDF5 file")


def _deflate_zeros(n: int, piece: int = 1 << 20) -> bytes:
    """The zlib stream of ``n`` zero bytes, made in milliseconds: after a full flush deflate
    forgets its history, so every 1 MiB piece compresses to the same bytes; the Adler-32 of
    zeros is (n mod 65521) << 16 | 1."""
    c = zlib.compressobj(9)
    head = c.compress(bytes(piece)) + c.flush(zlib.Z_FULL_FLUSH)
    body = c.compress(bytes(piece)) + c.flush(zlib.Z_FULL_FLUSH)
    assert c.compress(bytes(piece)) + c.flush(zlib.Z_FULL_FLUSH) == body
    k, rest = divmod(n, piece)
    tail = c.compress(bytes(rest)) + c.flush(zlib.Z_FINISH)
    stream = head + body * (k - 2) + tail[:-4] + struct.pack(">I", ((n % 65521) << 16) | 1)
    assert zlib.decompressobj().decompress(stream[:200000], 10) == bytes(10)  # a real stream
    return stream


def _chunk_bomb(path: Path, preds, frames) -> int:
    """A valid submission but for one frame that sits in a 31000x31000 float32 deflate chunk
    (3.6 GiB once inflated; a few MB on disk)."""
    write_submission(path, preds, META)
    n = 31000 * 31000 * 4
    with h5py.File(path, "a") as f:
        del f[frames[0]]
        d = f.create_dataset(frames[0], (H, W), np.float32, maxshape=(None, None),
                             chunks=(31000, 31000), compression="gzip")  # fmt: skip
        d.id.write_direct_chunk((0, 0), _deflate_zeros(n))
    return n


# Peak memory of the child itself: VmHWM starts fresh at exec, while ru_maxrss on Linux keeps the
# parent's peak across fork + exec (a pytest process that imported torch reads ~700 MB).
_MEASURE = """
import re, sys
from uavid3d.bench.submission import validate
rep = validate(sys.argv[1], sys.argv[2])
status = open("/proc/self/status").read()
print(int(re.search(r"VmHWM:\\s+(\\d+) kB", status).group(1)) // 1024)
print(rep.text())
"""


def test_hdf5_chunk_bomb_refused_with_bounded_memory(gt, preds, tmp_path, frames):
    import subprocess
    import sys

    sub = tmp_path / "bomb.h5"
    inflated = _chunk_bomb(sub, preds, frames)
    assert inflated > 3.5 * 2**30 and sub.stat().st_size < 20e6
    r = subprocess.run([sys.executable, "-c", _MEASURE, str(sub), str(gt)], capture_output=True,
                       text=True, timeout=120, check=True)  # fmt: skip
    peak_mb, text = int(r.stdout.split("\n", 1)[0]), r.stdout.split("\n", 1)[1]
    assert f"/{frames[0]}: HDF5 chunk shape (31000, 31000)" in text and "refused unread" in text
    assert "nothing is scored" in text and peak_mb < 300, (peak_mb, text)
    # A chunk index that declares a stored chunk larger than a frame can need: refused too.
    with h5py.File(sub, "a") as f:
        del f[frames[0]]
        d = f.create_dataset(frames[0], (H, W), np.float32, chunks=(H, W), compression="gzip")
        d.id.write_direct_chunk((0, 0), b"\0" * (H * W * 4 * 2))
    _check(validate(sub, gt), f"/{frames[0]}: HDF5 chunk 0 declares {H * W * 8} stored bytes")


def test_folder_file_with_two_hard_links_refused(gt, preds, tmp_path, frames):
    sub = write_submission(tmp_path / "s", preds, META)
    target = tmp_path / "elsewhere.npy"
    os.link(sub / f"{frames[1]}.npy", target)
    _check(validate(sub, gt), f"{frames[1]}.npy: file with 2 hard links refused")
