"""Benchmark submissions: validation of untrusted predictions, then scoring through
``uavid3d evaluate`` (``uavid3d submit validate|evaluate SUBMISSION --data GT_ROOT``).

A submission is a folder, a ``.zip`` or an ``.h5`` file holding

* ``submission.yaml``: ``method``, ``model``, ``prediction_kind`` (``metric-depth``,
  ``relative-depth`` or ``relative-disparity``), ``scaling`` (the methods to apply, e.g.
  ``[tandepth, camera-height]``; ``none`` scores a metric prediction as it is),
  ``protocol_version``; optional ``png_scale`` (needed for PNG frames: metres or units =
  value / png_scale), ``resolution: [H, W]`` (default: the GT size; the protocol resizes
  predictions to the GT size before scaling), ``authors``, ``url``, ``description``.
* one prediction per frame, named ``<frame_id>.npy`` (float32, (H, W)) or ``<frame_id>.png``
  (16-bit grey), at the submission root or in ``<scene>/`` folders (needed where a frame id
  occurs in several scenes, as in the synthetic presets); a zip may put everything under one top
  folder (the one holding ``submission.yaml``). In an ``.h5`` file: one dataset per frame named
  ``<frame_id>`` at the root or in a ``/<scene>`` group (float32, or uint16 with ``png_scale``)
  and ``submission.yaml`` as a 1-D uint8 (or fixed-length string) dataset.

Everything in a submission is untrusted. The checks, all done before any pixel data is read:

* no pickles: ``.npy`` magic and header are parsed with ``numpy.lib.format`` (bounded header,
  literal evaluation only); the dtype must be exactly float32 (object / structured / subarray
  dtypes are refused) and the shape exactly the expected one, so a forged header that claims
  40 GB is refused without allocating anything; data are then read with an exact byte count;
* archives are read member by member, never extracted: names pass an allow-list (no paths, no
  ``..``, no absolute names, no links, no duplicates), only stored/deflated members, declared
  sizes are checked against per-member and total caps, and every member is streamed with a cap
  (a member that inflates past its declared size fails its CRC; one that inflates past the cap is
  cut off and refused);
* folders: regular files only (no symlinks, devices or FIFOs), opened with ``O_NOFOLLOW``;
* HDF5: inspected with the low-level API: soft, external and user-defined links, groups,
  external storage, virtual datasets and filters other than deflate/shuffle/fletcher32/lzf are
  refused; type and shape are checked before reading;
* PNG: signature, chunk structure, CRCs and IHDR (size, 16-bit grey) are checked before
  decoding; compressed ancillary chunks (``zTXt``, ``iTXt``, ``iCCP``) and animation are refused;
* values: NaN, Inf and negative values are counted and reported per frame;
* missing, unexpected and duplicate frames are reported.

Every problem goes into one :class:`ValidationReport`; a submission with any problem is not
scored at all (nothing partially scored). Scoring writes the validated predictions as
``<frame_id>.npy`` float32 into a fresh folder and calls the library function of
``uavid3d evaluate`` on it, so the numbers are exactly those of ``uavid3d evaluate``.

This module puts the checks together; the readers of containers and files are in
:mod:`uavid3d.bench.submission_io`, the rules of ``submission.yaml``, file names and values (and
``write_submission``) in :mod:`uavid3d.bench.submission_format`.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .submission_format import _FRAME_RE, PREDICTION_KINDS, YAML_NAME, _value_problem, parse_meta
from .submission_io import (
    _HDF5_SIG,
    Limits,
    _Folder,
    _frame_cap,
    _h5_scan,
    _h5_yaml_bytes,
    _Member,
    _read_member,
    _read_npy,
    _read_png,
    _TooBig,
    _Zip,
    h5_chunk_problem,
)

DEFAULT_LIMITS = Limits()  # frozen: one shared default

__all__ = [
    "PREDICTION_KINDS",
    "Limits",
    "ValidationReport",
    "SubmissionError",
    "expected_frames",
    "validate",
    "evaluate_submission",
]


class SubmissionError(InputError):
    """A submission failed validation; ``.report`` holds every problem."""

    def __init__(self, report: ValidationReport):
        super().__init__(report.text())
        self.report = report


@dataclass
class ValidationReport:
    submission: str
    container: str = ""
    meta: dict | None = None
    expected: int = 0
    valid: int = 0
    problems: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, msg: str) -> None:
        self.problems.append(msg)

    def text(self) -> str:
        head = (f"submission {self.submission} ({self.container or 'unreadable'}): "
                f"{self.valid}/{self.expected} frames valid, ")  # fmt: skip
        if self.ok:
            return head + "no problems"
        lines = [head + f"{len(self.problems)} problem(s); nothing is scored:"]
        lines += [f"  - {p}" for p in self.problems]
        return "\n".join(lines)

    def to_json(self) -> dict:
        d = asdict(self)
        d["ok"] = self.ok
        return d


# -- expected frames ---------------------------------------------------------------------------
@dataclass
class _Expected:
    """The evaluated set: ``shapes[(scene, frame_id)] = (H, W)``; ``scenes_of[frame_id]``;
    ``split_of[(scene, frame_id)]``: the protocol split of the frame (``val``, ``test``) or
    the split asked for."""

    shapes: dict[tuple[str, str], tuple[int, int]]
    scenes_of: dict[str, list[str]]
    split_of: dict[tuple[str, str], str] = field(default_factory=dict)
    protocol: object = None  # the BenchProtocol the submission's yaml is checked against

    @property
    def scenes(self) -> set[str]:
        return {s for s, _ in self.shapes}


def protocol_splits(data_root, split: str = "auto", splits=None, protocol=None) -> list[str]:
    """The splits a submission covers: ``auto`` is the protocol's calibration and scoring
    splits (``val``, ``test``) where the dataset has both frame lists, else ``all``."""
    if split != "auto":
        return [split]
    from ..data.splits import resolve_split_file

    if protocol is None:
        from .protocol import load_protocol

        protocol = load_protocol()
    want = [protocol.calibration_split, protocol.score_split]
    try:
        index = json.loads((Path(data_root) / "dataset.json").read_text())
        for sp in want:
            resolve_split_file(data_root, index, sp, splits)
    except (InputError, OSError, ValueError):
        return ["all"]  # no frame lists (or no dataset: UAVid3D then says so)
    return want


def expected_frames(data_root, *, split: str = "auto", kind: str = "all", splits=None,
                    protocol=None) -> _Expected:  # fmt: skip
    """The frames a submission for ``data_root`` must cover: those of
    :func:`protocol_splits` (``split="all"``: every frame, what ``uavid3d evaluate`` scores)."""
    from ..data.dataset import UAVid3D
    from .protocol import load_protocol

    protocol = protocol or load_protocol()
    shapes, scenes_of, split_of = {}, {}, {}
    for sp in protocol_splits(data_root, split, splits, protocol):
        ds = UAVid3D(data_root, split=sp, kind=kind, modalities=(), splits=splits)
        for scene, fid in ds.frames:
            if (scene, fid) in shapes:
                raise InputError(f"{data_root}: frame {scene}/{fid} is in two splits of the protocol")
            shapes[(scene, fid)] = tuple(ds.scene_meta(scene).image_size)
            scenes_of.setdefault(fid, []).append(scene)
            split_of[(scene, fid)] = sp
    if not shapes:
        raise InputError(f"{data_root}: no frames for split={split!r}, kind={kind!r}")
    return _Expected(shapes, scenes_of, split_of, protocol)


def _classify(rel: str, expected: _Expected) -> tuple[tuple[str, str] | None, str, str | None]:
    """``((scene, frame_id), ext, problem)`` of a prediction file name below the root."""
    parts = rel.split("/")
    mt = _FRAME_RE.match(parts[-1])
    if not mt or len(parts) > 2:
        return None, "", f"unexpected file (allowed: {YAML_NAME}, [<scene>/]<frame_id>.npy|.png)"
    fid, ext = mt.groups()
    if len(parts) == 2:
        scene = parts[0]
        if (scene, fid) not in expected.shapes:
            return None, ext, f"{fid} is not a frame of scene {scene!r} in the evaluated set"
        return (scene, fid), ext, None
    scenes = expected.scenes_of.get(fid, [])
    if not scenes:
        return None, ext, f"{fid} is not a frame of the evaluated set"
    if len(scenes) > 1:
        return None, ext, (f"frame id {fid} exists in scenes {scenes}: name the file "
                           f"<scene>/{fid}.{ext}")  # fmt: skip
    return (scenes[0], fid), ext, None


# -- validation ----------------------------------------------------------------------------------
def validate(submission, data_root, *, split: str = "auto", kind: str = "all", splits=None,
             limits: Limits = DEFAULT_LIMITS, protocol=None, expected: _Expected | None = None,
             sink: Callable[[str, str, np.ndarray], None] | None = None) -> ValidationReport:  # fmt: skip
    """Check a submission against the frames of ``data_root``; returns one report naming every
    problem. ``sink(scene, frame_id, float32 array)`` receives each valid frame while no
    problem is known yet (scoring uses it; it is not called for a failing submission's rest).
    ``split``: see :func:`protocol_splits`; ``protocol``: default the repository's file."""
    path = Path(submission)
    report = ValidationReport(str(path))
    if expected is None:
        expected = expected_frames(data_root, split=split, kind=kind, splits=splits, protocol=protocol)
    report.expected = len(expected.shapes)
    if not path.exists() and not path.is_symlink():
        raise InputError(f"{path}: submission does not exist")
    if path.is_symlink():
        report.add(f"{path}: the submission itself is a symbolic link; refused")
        return report
    if path.is_dir():
        _validate_files(path, "folder", expected, report, limits, sink)
    elif path.suffix.lower() == ".zip":
        _validate_files(path, "zip", expected, report, limits, sink)
    elif path.suffix.lower() in (".h5", ".hdf5"):
        _validate_h5(path, expected, report, limits, sink)
    else:
        report.add(f"{path}: a submission is a folder, a .zip or an .h5 file")
    return report


def _shape_for(meta, key, expected: _Expected):
    res = (meta or {}).get("resolution")
    return tuple(res) if res else expected.shapes[key]


def _max_members(expected: _Expected, limits: Limits) -> int:
    return len(expected.shapes) + len(expected.scenes) + 1 + limits.max_extra_members


def _validate_files(path, kind, expected: _Expected, report, limits, sink):
    report.container = kind
    max_members = _max_members(expected, limits)
    try:
        if kind == "zip":
            if path.stat().st_size > limits.max_total_bytes:
                report.add(f"archive is {path.stat().st_size} bytes, over the {limits.max_total_bytes} limit")
                return
            src = _Zip(path, report, expected.scenes, max_members)
        else:
            src = _Folder(path, report, expected.scenes, max_members)
            if len(src.members) > max_members:
                report.add(f"more than the {max_members} files allowed")
                return
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError) as e:
        report.add(f"{path}: unreadable {kind} ({e})")
        return
    try:
        by_rel = {m.rel: m for m in src.members}
        meta = None
        ym = by_rel.get(YAML_NAME)
        if ym is None:
            report.add(f"{YAML_NAME}: missing")
        elif ym.size > limits.max_yaml_bytes:
            report.add(f"{YAML_NAME}: {ym.size} bytes, over the {limits.max_yaml_bytes} limit")
        else:
            text = _read_member(src, ym, limits.max_yaml_bytes, report)
            if text is not None:
                meta = report.meta = parse_meta(text, report, expected.protocol)
        frames: dict[tuple[str, str], tuple[_Member, str]] = {}
        for m in src.members:
            if m.rel == YAML_NAME:
                continue
            key, ext, bad = _classify(m.rel, expected)
            if bad:
                report.add(f"{m.name}: {bad}")
            elif key in frames:
                report.add(f"{m.name}: a second prediction for frame {key[0]}/{key[1]} ({frames[key][0].name})")
            else:
                frames[key] = (m, ext)
        _check_missing(expected, frames, report)
        if not _resolution_ok(meta, report, limits):
            return
        total = sum(m.size for m in src.members)
        if total > limits.max_total_bytes:
            report.add(f"declared sizes add up to {total} bytes, over the {limits.max_total_bytes} limit")
            return
        scale = (meta or {}).get("png_scale")
        for key, (m, ext) in sorted(frames.items()):
            shape = _shape_for(meta, key, expected)
            cap = _frame_cap(shape, ext)
            if m.size > cap:
                report.add(f"{m.name}: declares {m.size} bytes, more than a {shape[0]}x{shape[1]} "
                           f"{ext} can need ({cap}); refused unread")  # fmt: skip
                continue
            try:
                with src.open(m, cap) as f:
                    if ext == "npy":
                        arr, bad = _read_npy(f, shape, limits)
                    else:
                        arr, bad = _read_png(f, shape, cap, scale)
            except _TooBig:
                report.add(f"{m.name}: inflates past {cap} bytes (decompression bomb); refused")
                continue
            except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
                why = "corrupt member or sizes that lie (zip bomb pattern)" if kind == "zip" else "unreadable"
                report.add(f"{m.name}: refused, {why} ({e})")
                continue
            _accept(m.name, key, arr, bad, report, sink)
    finally:
        src.close()


def _resolution_ok(meta, report, limits) -> bool:
    res = (meta or {}).get("resolution")
    if res and res[0] * res[1] > limits.max_pixels:
        report.add(f"{YAML_NAME}: resolution {res[0]}x{res[1]} exceeds {limits.max_pixels} pixels")
        return False
    return True


def _check_missing(expected: _Expected, frames, report):
    missing = [f"{s}/{f}" for s, f in sorted(set(expected.shapes) - set(frames))]
    if missing:
        report.missing = missing
        more = f", ... ({len(missing) - 10} more)" if len(missing) > 10 else ""
        report.add(f"{len(missing)} of {len(expected.shapes)} frames have no prediction: "
                   f"{', '.join(missing[:10])}{more}")  # fmt: skip


def _accept(name, key, arr, bad, report, sink):
    if bad is None:
        bad = _value_problem(arr, (report.meta or {}).get("prediction_kind"))
    if bad:
        report.add(f"{name}: {bad}")
        return
    report.valid += 1
    if sink is not None and report.ok:
        sink(key[0], key[1], arr)


def _validate_h5(path, expected: _Expected, report, limits, sink):
    import h5py

    report.container = "hdf5"
    try:
        with open(path, "rb") as f:
            if f.read(8) != _HDF5_SIG:
                report.add(f"{path}: not an HDF5 file (or has a user block; refused)")
                return
        if path.stat().st_size > limits.max_total_bytes:
            report.add(f"{path}: {path.stat().st_size} bytes, over the {limits.max_total_bytes} limit")
            return
        h5file = h5py.h5f.open(str(path).encode(), h5py.h5f.ACC_RDONLY)
    except OSError as e:
        report.add(f"{path}: unreadable HDF5 ({e})")
        return
    try:
        datasets: dict[str, object] = {}  # rel name -> DatasetID
        budget = [_max_members(expected, limits)]
        _h5_scan(h5py.h5g.open(h5file, b"/"), "", expected.scenes, datasets, report, budget)
        if budget[0] < 0:
            report.add(f"more than the {_max_members(expected, limits)} HDF5 objects allowed")
            return
        meta = None
        y = datasets.pop(YAML_NAME, None)
        if y is None:
            report.add(f"/{YAML_NAME}: missing (a uint8 dataset holding the YAML text)")
        else:
            text = _h5_yaml_bytes(y, limits, report)
            if text is not None:
                meta = report.meta = parse_meta(text, report, expected.protocol)
        frames = {}
        for rel, obj in datasets.items():
            key, _, bad = _classify(rel + ".npy", expected)  # same naming, without an extension
            if rel.endswith((".npy", ".png")):
                bad = "unexpected dataset name (one dataset per frame, named <frame_id>)"
            if bad:
                report.add(f"/{rel}: {bad.replace('.npy', '')}")
            elif key in frames:
                report.add(f"/{rel}: a second prediction for frame {key[0]}/{key[1]}")
            else:
                frames[key] = (rel, obj)
        _check_missing(expected, frames, report)
        if not _resolution_ok(meta, report, limits):
            return
        scale = (meta or {}).get("png_scale")
        for key, (rel, obj) in sorted(frames.items()):
            name = f"/{rel}"
            shape = _shape_for(meta, key, expected)
            tid = obj.get_type()
            cls, size = tid.get_class(), tid.get_size()
            is_f4 = cls == h5py.h5t.FLOAT and size == 4
            is_u2 = cls == h5py.h5t.INTEGER and size == 2 and tid.get_sign() == h5py.h5t.SGN_NONE
            if not (is_f4 or is_u2):
                report.add(f"{name}: HDF5 type class {cls} of {size} bytes refused (float32 or uint16)")
                continue
            if tuple(obj.shape) != tuple(shape):
                report.add(f"{name}: shape {tuple(obj.shape)} refused (expected exactly {tuple(shape)})")
                continue
            if is_u2 and scale is None:
                report.add(f"{name}: uint16 prediction but {YAML_NAME} declares no png_scale")
                continue
            bad = h5_chunk_problem(obj, shape[0] * shape[1] * size)
            if bad:
                report.add(f"{name}: {bad}")
                continue
            try:
                if is_f4:
                    arr = np.empty(shape, np.float32)
                    obj.read(h5py.h5s.ALL, h5py.h5s.ALL, arr)
                else:
                    raw = np.empty(shape, np.uint16)
                    obj.read(h5py.h5s.ALL, h5py.h5s.ALL, raw)
                    arr = (raw.astype(np.float32) / np.float32(scale)).astype(np.float32)
            except (OSError, ValueError, TypeError) as e:
                report.add(f"{name}: unreadable ({e})")
                continue
            _accept(name, key, arr, None, report, sink)
    finally:
        h5file.close()


# -- scoring -------------------------------------------------------------------------------------
def evaluate_submission(submission, data_root, out, *, methods=None, split: str = "auto",
                        kind: str = "all", splits=None, limits: Limits = DEFAULT_LIMITS,
                        command: list[str] | None = None, protocol=None,
                        gdem_cache=None) -> dict:  # fmt: skip
    """Validate, then score as the benchmark protocol says (docs/protocol.md). Raises
    :class:`SubmissionError` (with the full report) when anything is wrong; nothing is scored
    then, and ``out`` is left as it was.

    ``methods`` (default the submission's ``scaling``) are names from ``leaderboard/protocol.yaml``
    (``protocol``), built with its parameters. Where the dataset has ``val`` and ``test`` frame
    lists (``split="auto"``), the submission covers both: ``fixed`` and the CSF rough scaling
    are calibrated on its val predictions (``uavid3d calibrate``; ``out/calibration.json``) and
    its test frames are scored (``uavid3d evaluate``); ``split="all"`` (or a dataset without
    those lists) scores every frame, with methods that need no calibration only.

    ``out`` must be absent, empty or an earlier result (:func:`~uavid3d.bench.submission_score.check_out`);
    it receives ``predictions/<scene>/<frame_id>.npy`` (the scored frames, as ``uavid3d evaluate
    --pred`` reads them), ``val-predictions/``, ``submission.json`` (the report) and evaluate's
    files, all at once when the scoring completed. Returns evaluate's summary.
    ``gdem_cache``: where GDEM tiles are prepared from the ground truth (evaluate's default).
    """
    from .submission_score import score_submission

    return score_submission(submission, data_root, out, methods=methods, split=split, kind=kind,
                            splits=splits, limits=limits, command=command, protocol=protocol,
                            gdem_cache=gdem_cache)  # fmt: skip
