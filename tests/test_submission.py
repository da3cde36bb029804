"""Submissions are untrusted: every hostile one is refused with a clear report and no crash,
nothing is read before its header/declared size passed; a valid one is taken bit for bit.
Real files: npy written by numpy, real zip archives, real HDF5 files, real PNGs."""

from __future__ import annotations

import argparse
import importlib.util
import io
import json
import os
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from submission_support import META, H, W
from submission_support import check_refused as _check
from submission_support import npy_bytes as _npy

from uavid3d.bench.submission import (
    Limits,
    SubmissionError,
    evaluate_submission,
    validate,
)
from uavid3d.bench.submission_format import write_submission
from uavid3d.bench.submission_io import _Capped, _png_check, _read_npy
from uavid3d.cli.submit import register
from uavid3d.data.fake import make_fake_dataset
from uavid3d.errors import InputError


def _sunk(sub, gt):
    got = {}
    rep = validate(sub, gt, sink=lambda scene, fid, a: got.__setitem__(fid, a))
    return rep, got


# -- valid submissions ---------------------------------------------------------------------------
@pytest.mark.parametrize("container", ["folder", "zip", "h5"])
def test_valid_npy_submission_taken_bit_for_bit(gt, preds, tmp_path, container):
    out = tmp_path / {"folder": "sub", "zip": "sub.zip", "h5": "sub.h5"}[container]
    write_submission(out, preds, META)
    rep, got = _sunk(out, gt)
    assert rep.ok, rep.text()
    assert rep.valid == rep.expected == 4 and rep.meta["model"] == "Depth Anything"
    assert got.keys() == preds.keys()
    for f in preds:
        assert got[f].dtype == np.float32 and np.array_equal(got[f], preds[f])


def test_valid_png_submission_with_declared_scale(gt, preds, tmp_path):
    meta = {**META, "prediction_kind": "metric-depth", "png_scale": 256.0}
    metric = {f: 40 + 100 * a for f, a in preds.items()}
    for container in ("sub_png", "sub_png.zip", "sub_png.h5"):
        write_submission(tmp_path / container, metric, meta, fmt="png")
        rep, got = _sunk(tmp_path / container, gt)
        assert rep.ok, rep.text()
        for f, a in metric.items():
            np.testing.assert_allclose(got[f], a, atol=0.5 / 256)


def test_zip_with_one_top_folder_and_fortran_order(gt, preds, tmp_path):
    z = tmp_path / "top.zip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("mysub/", b"")
        zf.writestr("mysub/submission.yaml", yaml.safe_dump(META))
        for f, a in preds.items():
            zf.writestr(f"mysub/{f}.npy", _npy(np.asfortranarray(a)))
    rep, got = _sunk(z, gt)
    assert rep.ok, rep.text()
    assert all(np.array_equal(got[f], preds[f]) for f in preds)


@pytest.mark.parametrize("container", ["folder", "zip", "h5"])
def test_frame_ids_repeated_across_scenes_need_scene_folders(tmp_path, container):
    # Like the synthetic presets, whose sequences are seq1..seq3 in every scene.
    gt = make_fake_dataset(tmp_path / "gt", scenes=("alpha", "beta"), frames_per_sequence=2,
                           size=(8, 16), sparse_every=0)  # fmt: skip
    for s in ("alpha", "beta"):  # rename both scenes' sequence to "seq1"
        d = gt / s
        for sub in ("rgb", "depth"):
            for p in sorted((d / sub).iterdir()):
                p.rename(p.with_name(p.name.replace(f"{s}seq0", "seq1")))
        (d / "frames.csv").write_text((d / "frames.csv").read_text().replace(f"{s}seq0", "seq1"))
        from uavid3d.store import write_manifest

        write_manifest(d)
    ids = ["seq1_000000", "seq1_000010"]
    p = {f"{s}/{f}": np.full((8, 16), 0.5, np.float32) for s in ("alpha", "beta") for f in ids}
    name = {"folder": "q", "zip": "q.zip", "h5": "q.h5"}[container]
    got = {}
    rep = validate(write_submission(tmp_path / name, p, META), gt,
                   sink=lambda s, f, a: got.__setitem__(f"{s}/{f}", a))  # fmt: skip
    assert rep.ok, rep.text()
    assert sorted(got) == sorted(p)
    flat = write_submission(tmp_path / ("flat-" + name), {f: np.ones((8, 16), np.float32) for f in ids}, META)
    _check(validate(flat, gt), "frame id seq1_000000 exists in scenes ['alpha', 'beta']: name the file",
           "4 of 4 frames have no prediction")


# -- hostile submissions -------------------------------------------------------------------------
def test_pickled_object_array_refused(gt, preds, tmp_path, frames):
    sub = write_submission(tmp_path / "s", preds, META)
    obj = np.empty((H, W), dtype=object)
    obj[:] = 1.0
    (sub / f"{frames[0]}.npy").write_bytes(_npy(obj, allow_pickle=True))
    rep = validate(sub, gt)
    _check(rep, f"{frames[0]}.npy: object dtype", "pickle")
    assert rep.valid == 3


def test_forged_header_claiming_40gb_refused_unread(gt, preds, tmp_path, frames):
    sub = write_submission(tmp_path / "s", preds, META)
    hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(hdr, {"descr": "<f4", "fortran_order": False, "shape": (100_000, 100_000)})
    (sub / f"{frames[1]}.npy").write_bytes(hdr.getvalue() + b"\0" * 64)
    rep = validate(sub, gt)
    _check(rep, f"{frames[1]}.npy", "(100000, 100000) refused", f"expected exactly ({H}, {W})")
    # Same in a zip, where the member also declares a small size: still refused on the header.
    z = tmp_path / "s.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("submission.yaml", yaml.safe_dump(META))
        for f in frames:
            zf.write(sub / f"{f}.npy", f"{f}.npy")
    _check(validate(z, gt), "(100000, 100000) refused")


def test_wrong_dtype_and_malformed_npy(gt, preds, tmp_path, frames):
    sub = write_submission(tmp_path / "s", preds, META)
    (sub / f"{frames[0]}.npy").write_bytes(_npy(preds[frames[0]].astype(np.float64)))
    (sub / f"{frames[1]}.npy").write_bytes(b"\x93NUMPY\x01\x00\x10\x00{'descr': __import__('os')")
    (sub / f"{frames[2]}.npy").write_bytes(_npy(preds[frames[2]])[:-10])
    (sub / f"{frames[3]}.npy").write_bytes(_npy(preds[frames[3]]) + b"junk")
    rep = validate(sub, gt)
    _check(rep, "dtype <f8 refused (float32 required)", "malformed .npy header", "truncated", "trailing bytes")
    assert rep.valid == 0


def test_zip_slip_names_refused(gt, preds, tmp_path, frames):
    z = tmp_path / "slip.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("submission.yaml", yaml.safe_dump(META))
        for f in frames[1:]:
            zf.writestr(f"{f}.npy", _npy(preds[f]))
        zf.writestr(f"../../{frames[0]}.npy", _npy(preds[frames[0]]))
        zf.writestr("/etc/cron.d/evil", b"* * * * * root true")
        zf.writestr("sub\\..\\x.npy", b"")
        info = zipfile.ZipInfo("link.npy")
        info.external_attr = (0o120777 << 16)
        zf.writestr(info, "/etc/passwd")
    rep = validate(z, gt)
    _check(rep, "'../../", "zip-slip", "absolute member name refused", "backslash",
           "link.npy: symbolic link member refused", f"1 of 4 frames have no prediction: alpha/{frames[0]}")
    assert not (tmp_path.parent / f"{frames[0]}.npy").exists()


def test_zip_bombs_refused(gt, preds, tmp_path, frames):
    # 1) Honest headers: a member that declares 256 MiB for a 24x48 frame is refused unread.
    z = tmp_path / "bomb.zip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("submission.yaml", yaml.safe_dump(META))
        for f in frames[1:]:
            zf.writestr(f"{f}.npy", _npy(preds[f]))
        with zf.open(f"{frames[0]}.npy", "w", force_zip64=True) as m:
            block = b"\0" * (1 << 20)
            for _ in range(256):
                m.write(block)
    assert z.stat().st_size < 2 << 20  # ~250 KB that inflates to 256 MiB
    _check(validate(z, gt), f"{frames[0]}.npy: declares 268435456 bytes", "refused unread")
    # 2) Lying headers: the sizes claim 4 KiB, the data inflate to 64 MiB. Streaming with a cap
    #    stops at the declared size and the CRC check refuses the member.
    z2 = tmp_path / "liar.zip"
    with zipfile.ZipFile(z2, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("submission.yaml", yaml.safe_dump(META))
        for f in frames[1:]:
            zf.writestr(f"{f}.npy", _npy(preds[f]))
        zf.writestr(f"{frames[0]}.npy", _npy(np.zeros((4096, 4096), np.float32)))
    raw = bytearray(z2.read_bytes())
    name = f"{frames[0]}.npy".encode()
    big = 4096 * 4096 * 4 + 128
    for sig, off in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):  # local header, central directory
        i = raw.find(sig + b"", 0)
        while i != -1:
            n = struct.unpack("<H", raw[i + (26 if sig == b"PK\x03\x04" else 28) : i + (28 if sig == b"PK\x03\x04" else 30)])[0]
            start = i + (30 if sig == b"PK\x03\x04" else 46)
            if raw[start : start + n] == name:
                assert struct.unpack("<I", raw[i + off : i + off + 4])[0] == big
                raw[i + off : i + off + 4] = struct.pack("<I", 4096)
            i = raw.find(sig, i + 4)
    z2.write_bytes(bytes(raw))
    rep = validate(z2, gt)
    _check(rep, f"{frames[0]}.npy")
    assert any(("CRC" in p or "shape" in p or "truncated" in p) for p in rep.problems), rep.text()


def test_nan_inf_negative_frames_reported(gt, preds, tmp_path, frames):
    p = dict(preds)
    p[frames[0]] = p[frames[0]].copy()
    p[frames[0]][0, :3] = np.nan
    p[frames[1]] = p[frames[1]].copy()
    p[frames[1]][1, 1] = np.inf
    p[frames[2]] = -p[frames[2]]
    metric = {**META, "prediction_kind": "metric-depth"}
    for container in ("nan", "nan.zip", "nan.h5"):
        rep = validate(write_submission(tmp_path / container, p, metric), gt)
        _check(rep, f"{frames[0]}", "3 NaN, 0 Inf and 0 negative", "0 NaN, 1 Inf and 0 negative",
               f"0 NaN, 0 Inf and {H * W} negative")
        assert rep.valid == 1
        # SSI disparities are zero-median: negative values are legitimate there, NaN/Inf not.
        rep = validate(write_submission(tmp_path / ("rel-" + container), p, META), gt)
        _check(rep, "3 NaN, 0 Inf and 0 negative", "0 NaN, 1 Inf and 0 negative")
        assert rep.valid == 2


def test_wrong_shape_and_missing_and_unknown_frames(gt, preds, tmp_path, frames):
    p = {f: preds[f] for f in frames[:3]}
    p[frames[0]] = np.zeros((H + 1, W), np.float32)
    p["ghost_000001"] = preds[frames[3]]
    sub = write_submission(tmp_path / "s", p, META)
    (sub / "notes.txt").write_text("hi")
    rep = validate(sub, gt)
    _check(rep, f"shape ({H + 1}, {W}) refused", f"1 of 4 frames have no prediction: alpha/{frames[3]}",
           "ghost_000001 is not a frame of the evaluated set", "notes.txt: unexpected file")
    assert rep.missing == [f"alpha/{frames[3]}"]


def test_png_bomb_refused_before_decoding(gt, preds, tmp_path, frames):
    def chunk(t, body):
        return struct.pack(">I", len(body)) + t + body + struct.pack(">I", zlib.crc32(t + body))

    # 100000 x 100000 16-bit grey = 20 GB decoded, from a file of a few hundred bytes.
    rows = zlib.compress(b"\0" * (1 + 2 * 100_000) * 8, 9)
    bomb = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 100_000, 100_000, 16, 0, 0, 0, 0))
            + chunk(b"IDAT", rows) + chunk(b"IEND", b""))  # fmt: skip
    meta = {**META, "png_scale": 100.0}
    sub = write_submission(tmp_path / "s", {f: preds[f] for f in frames[1:]}, meta, fmt="png")
    (sub / f"{frames[0]}.png").write_bytes(bomb)
    rep = validate(sub, gt)
    _check(rep, f"{frames[0]}.png: PNG declares 100000x100000 pixels", "refused before decoding")
    # Right size, but a compressed text chunk (decoders may inflate it) and an 8-bit PNG.
    good = (tmp_path / "s" / f"{frames[1]}.png").read_bytes()
    ztxt = good[:33] + chunk(b"zTXt", b"k\0\0" + zlib.compress(b"A" * 10_000_000)) + good[33:]
    (sub / f"{frames[1]}.png").write_bytes(ztxt)
    import cv2

    (sub / f"{frames[2]}.png").write_bytes(cv2.imencode(".png", np.zeros((H, W), np.uint8))[1].tobytes())
    crc_bad = bytearray(good)
    crc_bad[30] ^= 0xFF
    (sub / f"{frames[3]}.png").write_bytes(bytes(crc_bad))
    rep = validate(sub, gt)
    _check(rep, "'zTXt' refused", "8-bit colour type 0; 16-bit greyscale required", "bad CRC")
    # PNG without a declared scale.
    sub2 = write_submission(tmp_path / "s2", preds, meta, fmt="png")
    (sub2 / "submission.yaml").write_text(yaml.safe_dump(META))
    _check(validate(sub2, gt), "declares no png_scale")


def test_folder_links_and_fifo_refused(gt, preds, tmp_path, frames):
    sub = write_submission(tmp_path / "s", {f: preds[f] for f in frames[2:]}, META)
    os.symlink(gt / "alpha" / "depth" / f"{frames[0]}.npy", sub / f"{frames[0]}.npy")
    os.mkfifo(sub / f"{frames[1]}.npy")  # reading it would block forever
    (sub / "nested").mkdir()
    rep = validate(sub, gt)
    _check(rep, f"{frames[0]}.npy: symbolic link refused", f"{frames[1]}.npy: not a regular file",
           "nested/: sub-folder refused (only <scene>/ folders")


def test_yaml_problems_all_named(gt, preds, tmp_path):
    sub = write_submission(tmp_path / "s", preds, META)
    (sub / "submission.yaml").write_text(
        "method: 3\nprediction_kind: depthish\nscaling: [magic]\nprotocol_version: '0.1'\nextra: 1\n"
    )
    rep = validate(sub, gt)
    _check(rep, "missing keys ['model']", "unknown keys ['extra']", "method must be a non-empty string",
           "prediction_kind 'depthish'", "scaling methods ['magic'] are not in the benchmark protocol",
           "protocol_version '0.1'")
    (sub / "submission.yaml").write_text("a: &x [1,2]\nb: [*x, *x, *x]\n")
    _check(validate(sub, gt), "YAML aliases refused")
    (sub / "submission.yaml").write_text("!!python/object/apply:os.system ['true']\n")
    _check(validate(sub, gt), "not valid YAML")
    # The submitter names methods; parameters (and calibration paths) are the benchmark's.
    spec = ["tandepth:calibration=/etc/passwd,csf.size=full", "nope:x=1", "tandepth"]
    (sub / "submission.yaml").write_text(yaml.safe_dump({**META, "scaling": spec}))
    rep = validate(sub, gt)
    _check(rep, f"scaling methods {spec[:2]} are not in the benchmark protocol", "allowed: ")
    allowed = rep.text().split("allowed: ", 1)[1].split(")", 1)[0].split(", ")
    assert {"camera-height", "fixed", "none", "reference-lsq", "tandepth"} <= set(allowed)
    assert not any(":" in a for a in allowed)  # names only, never specs
    assert "exists" not in rep.text() and "not found" not in rep.text()  # no server paths probed
    (sub / "submission.yaml").write_text(yaml.safe_dump({**META, "scaling": ["none"]}))
    _check(validate(sub, gt), "scaling 'none' keeps the scale of metric-depth predictions")
    (sub / "submission.yaml").unlink()
    _check(validate(sub, gt), "submission.yaml: missing")


def test_every_problem_in_one_report(gt, preds, tmp_path, frames):
    p = {f: preds[f] for f in frames[:3]}
    p[frames[0]] = np.full((H, W), np.nan, np.float32)
    p[frames[1]] = np.zeros((2, 2), np.float32)
    sub = write_submission(tmp_path / "s.zip", p, {**META, "prediction_kind": "nope"})
    rep = validate(sub, gt)
    assert len(rep.problems) == 4, rep.text()
    _check(rep, "prediction_kind 'nope'", "NaN", "shape (2, 2)", "frames have no prediction")
    assert json.loads(json.dumps(rep.to_json()))["ok"] is False


def test_member_count_and_not_a_submission(gt, preds, tmp_path):
    z = tmp_path / "many.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for i in range(40):
            zf.writestr(f"x{i}.txt", b"")
    _check(validate(z, gt), "40 members, more than the 22 allowed")
    (tmp_path / "junk.zip").write_bytes(b"PK\x05\x06 nope")
    _check(validate(tmp_path / "junk.zip", gt), "unreadable zip")
    (tmp_path / "s.tar").write_bytes(b"")
    _check(validate(tmp_path / "s.tar", gt), "a folder, a .zip or an .h5")
    with pytest.raises(InputError, match="does not exist"):
        validate(tmp_path / "absent", gt)


# -- scoring and CLI -----------------------------------------------------------------------------
def _cli(argv):
    p = argparse.ArgumentParser()
    register(p.add_subparsers())
    args = p.parse_args(argv)
    return args.func(args)


def test_cli_validate_exit_codes(gt, preds, tmp_path, capsys, frames):
    good = write_submission(tmp_path / "good.zip", preds, META)
    assert _cli(["submit", "validate", str(good), "--data", str(gt)]) == 0
    assert "4/4 frames valid, no problems" in capsys.readouterr().out
    bad = write_submission(tmp_path / "bad", {f: preds[f] for f in frames[1:]}, META)
    assert _cli(["submit", "validate", str(bad), "--data", str(gt), "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is False and out["missing"] == [f"alpha/{frames[0]}"]


def test_bad_submission_is_not_scored_at_all(gt, preds, tmp_path, frames):
    p = dict(preds)
    p[frames[3]] = np.full((H, W), np.nan, np.float32)  # the last frame read is the bad one
    sub = write_submission(tmp_path / "s", p, META)
    out = tmp_path / "out"
    with pytest.raises(SubmissionError) as ei:
        evaluate_submission(sub, gt, out)
    assert "NaN" in str(ei.value) and not ei.value.report.ok
    # Nothing is written: no out folder, and no staging folder left beside it.
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def _untimed(summary) -> str:
    return json.dumps({s: {m: {k: v for k, v in e.items() if k != "mean_ms"} for m, e in by.items()}
                       for s, by in summary.items()}, sort_keys=True)  # fmt: skip


@pytest.mark.skipif(importlib.util.find_spec("uavid3d.bench.evaluate") is None,
                    reason="uavid3d.bench.evaluate (issue 4) is not in this tree; `submit evaluate` "
                    "scores through it")  # fmt: skip
def test_valid_submission_scores_exactly_like_evaluate(gt, preds, tmp_path):
    from uavid3d.bench.evaluate import evaluate

    methods = ["reference-lsq", "reference-median"]  # need no calibration nor GDEM tiles
    for container, fmt in (("s.zip", "npy"), ("s.h5", "npy")):
        sub = write_submission(tmp_path / container, preds, {**META, "scaling": methods}, fmt=fmt)
        via_submit = evaluate_submission(sub, gt, tmp_path / f"a-{container}")
        # The same predictions laid out as `uavid3d evaluate --pred PRED_DIR` reads them.
        pred = tmp_path / "pred"
        pred.mkdir(exist_ok=True)
        for f, a in preds.items():
            np.save(pred / f"{f}.npy", a)
        direct = evaluate(gt, pred, methods, tmp_path / f"b-{container}", pred_kind=META["prediction_kind"])
        assert set(via_submit["alpha"]) == set(methods)
        # Exactly the same numbers (all but the timings; NaN-safe comparison through JSON).
        assert _untimed(via_submit) == _untimed(direct)
        on_disk = [json.loads((tmp_path / f"{s}-{container}" / "summary.json").read_text()) for s in "ab"]
        assert _untimed(on_disk[0]) == _untimed(on_disk[1]) == _untimed(json.loads(json.dumps(direct)))
        assert on_disk[0]["alpha"]["reference-lsq"]["n_scaled"] == 4
        for f in preds:
            saved = np.load(Path(tmp_path / f"a-{container}" / "predictions" / "alpha" / f"{f}.npy"))
            assert np.array_equal(saved, preds[f])


def test_cli_evaluate_prints_report_or_scores(gt, preds, tmp_path, capsys, frames):
    bad = write_submission(tmp_path / "bad.zip", {f: preds[f] for f in frames[1:]}, META)
    assert _cli(["submit", "evaluate", str(bad), "--data", str(gt), "--out", str(tmp_path / "o1")]) == 1
    assert "nothing is scored" in capsys.readouterr().out
    good = write_submission(tmp_path / "good.zip", preds, META)
    assert _cli(["submit", "evaluate", str(good), "--data", str(gt), "--out", str(tmp_path / "o2"),
                 "--methods", "reference-lsq"]) == 0  # fmt: skip
    summary = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert list(summary["alpha"]) == ["reference-lsq"]
    rec = json.loads((tmp_path / "o2" / "protocol.json").read_text())
    assert rec["command"][:3] == ["uavid3d", "submit", "evaluate"] and rec["pred_kind"] == META["prediction_kind"]
    # The results folder goes onto the leaderboard as it is: model and method from the submission.
    from uavid3d.bench.leaderboard import add_entry

    e = json.loads(add_entry(tmp_path / "o2", tmp_path / "lb", board="synthetic").read_text())
    assert (e["model"], e["method"]) == (META["model"], META["method"])
    assert e["command"].startswith("uavid3d submit evaluate") and e["results"][0]["scaling"] == "reference-lsq"


# -- fuzzing the parsers of untrusted bytes --------------------------------------------------------
_GOOD_NPY = _npy(np.ones((H, W), np.float32))


def _mutate(data: bytes, edits) -> bytes:
    b = bytearray(data)
    for pos, val in edits:
        b[pos % len(b)] = val
    return bytes(b)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.binary(max_size=400),
                 st.lists(st.tuples(st.integers(0, 200), st.integers(0, 255)), max_size=6)
                 .map(lambda e: _mutate(_GOOD_NPY, e)),
                 st.integers(0, len(_GOOD_NPY)).map(lambda n: _GOOD_NPY[:n])))  # fmt: skip
def test_npy_parser_never_crashes(data):
    arr, bad = _read_npy(_Capped(io.BytesIO(data), len(data) + 10), (H, W), Limits())
    assert (arr is None) != (bad is None)
    if arr is not None:
        assert arr.shape == (H, W) and arr.dtype == np.float32


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=64), st.lists(st.tuples(st.integers(0, 80), st.integers(0, 255)), max_size=4))
def test_png_checker_never_crashes(tail, edits):
    import cv2

    good = cv2.imencode(".png", np.ones((H, W), np.uint16))[1].tobytes()
    for data in (_mutate(good, edits), good + tail, good[: len(tail)]):
        assert _png_check(data, (H, W)) is None or isinstance(_png_check(data, (H, W)), str)
