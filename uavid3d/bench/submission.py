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
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import stat
import struct
import zipfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .. import PROTOCOL_VERSION
from ..errors import InputError

__all__ = [
    "PREDICTION_KINDS",
    "KNOWN_SCALING",
    "Limits",
    "ValidationReport",
    "SubmissionError",
    "expected_frames",
    "validate",
    "evaluate_submission",
    "write_submission",
    "register",
]

PREDICTION_KINDS = ("metric-depth", "relative-depth", "relative-disparity")
# Used only where the scaling registry cannot be imported; normally uavid3d.scaling decides.
KNOWN_SCALING = ("reference-median", "reference-lsq", "fixed", "camera-height", "tandepth")
YAML_NAME = "submission.yaml"
_REQUIRED = ("method", "model", "prediction_kind", "scaling", "protocol_version")
_OPTIONAL = ("png_scale", "resolution", "authors", "url", "description", "date")
_FRAME_RE = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]{0,127})\.(npy|png)$")
_TOKEN_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_HDF5_SIG = b"\x89HDF\r\n\x1a\n"
# Ancillary PNG chunks that decoders never inflate; anything else beyond IHDR/IDAT/IEND is refused.
_PNG_SAFE = {b"IHDR", b"IDAT", b"IEND", b"tEXt", b"pHYs", b"gAMA", b"sBIT", b"tIME", b"bKGD",
             b"cHRM", b"sRGB"}  # fmt: skip
_H5_FILTERS = {1: "deflate", 2: "shuffle", 3: "fletcher32", 32000: "lzf"}


class SubmissionError(InputError):
    """A submission failed validation; ``.report`` holds every problem."""

    def __init__(self, report: ValidationReport):
        super().__init__(report.text())
        self.report = report


@dataclass(frozen=True)
class Limits:
    """Caps on what a submission may make us read. Per-frame caps follow from the expected
    shape; these bound everything else."""

    max_yaml_bytes: int = 64 * 1024
    max_pixels: int = 4096 * 4096  # per frame, also bounds the declared resolution
    max_extra_members: int = 16  # members beyond the expected frames + yaml
    max_total_bytes: int = 64 * 1024**3
    npy_header_bytes: int = 10_000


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
    """The evaluated set: ``shapes[(scene, frame_id)] = (H, W)``; ``scenes_of[frame_id]``."""

    shapes: dict[tuple[str, str], tuple[int, int]]
    scenes_of: dict[str, list[str]]

    @property
    def scenes(self) -> set[str]:
        return {s for s, _ in self.shapes}


def expected_frames(data_root, *, split: str = "all", kind: str = "all", splits=None) -> _Expected:
    """The frames a submission for ``data_root`` must cover (those ``uavid3d evaluate`` scores
    for ``split="all", kind="all"``)."""
    from ..data.dataset import UAVid3D

    ds = UAVid3D(data_root, split=split, kind=kind, modalities=(), splits=splits)
    shapes, scenes_of = {}, {}
    for scene, fid in ds.frames:
        shapes[(scene, fid)] = tuple(ds.scene_meta(scene).image_size)
        scenes_of.setdefault(fid, []).append(scene)
    if not shapes:
        raise InputError(f"{data_root}: no frames for split={split!r}, kind={kind!r}")
    return _Expected(shapes, scenes_of)


# -- byte sources ------------------------------------------------------------------------------
class _TooBig(Exception):
    pass


class _Capped:
    """A read-only stream that refuses to deliver more than ``cap`` bytes."""

    def __init__(self, raw, cap: int):
        self.raw, self.left = raw, cap

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0:
            n = self.left + 1
        if n > self.left:
            data = self.raw.read(self.left + 1)
            if len(data) > self.left:
                raise _TooBig()
        else:
            data = self.raw.read(n)
        self.left -= len(data)
        return data


@dataclass
class _Member:
    name: str  # as in the container (for the report)
    rel: str  # path below the submission root: "<file>" or "<scene>/<file>"
    size: int  # declared size in bytes


class _Folder:
    """A submission folder: files at the top, or in one level of ``<scene>/`` folders."""

    kind = "folder"

    def __init__(self, path: Path, report: ValidationReport, scenes: set[str], max_members: int):
        self.path = path
        self.members: list[_Member] = []
        self._scan("", report, scenes, max_members)

    def _scan(self, sub: str, report, scenes, max_members):
        for e in sorted(os.scandir(self.path / sub), key=lambda e: e.name):
            if len(self.members) > max_members:
                return
            rel = f"{sub}{e.name}"
            st = e.stat(follow_symlinks=False)
            if stat.S_ISLNK(st.st_mode):
                report.add(f"{rel}: symbolic link refused")
            elif stat.S_ISDIR(st.st_mode):
                if not sub and e.name in scenes:
                    self._scan(f"{e.name}/", report, scenes, max_members)
                else:
                    report.add(f"{rel}/: sub-folder refused (only <scene>/ folders, one level)")
            elif not stat.S_ISREG(st.st_mode):
                report.add(f"{rel}: not a regular file (device, socket or FIFO) refused")
            else:
                self.members.append(_Member(rel, rel, st.st_size))

    @contextlib.contextmanager
    def open(self, m: _Member, cap: int) -> Iterator[_Capped]:
        fd = os.open(self.path / m.rel, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        with os.fdopen(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                raise OSError("not a regular file")
            yield _Capped(f, cap)

    def close(self):
        pass


class _Zip:
    """A zip read member by member from its central directory; never extracted."""

    kind = "zip"

    def __init__(self, path: Path, report: ValidationReport, scenes: set[str], max_members: int):
        self.zf = zipfile.ZipFile(path)  # parses the central directory only
        infos = self.zf.infolist()
        self.members: list[_Member] = []
        self._info: dict[str, zipfile.ZipInfo] = {}
        if len(infos) > max_members:
            report.add(f"archive has {len(infos)} members, more than the {max_members} allowed")
            return
        names = [i.filename for i in infos]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            report.add(f"duplicate member names refused: {dup[:10]}")
        # The submission root is where submission.yaml is: the archive root or one top folder.
        tops = [n[: -len(YAML_NAME)] for n in names if n.endswith(YAML_NAME) and n.count("/") <= 1]
        prefix = tops[0] if len(tops) == 1 and (not tops[0] or _TOKEN_RE.match(tops[0][:-1])) else ""
        spans = []
        for info in infos:
            n = info.filename
            bad = _bad_member_name(n)
            rel = n[len(prefix) :] if n.startswith(prefix) else None
            if bad is None and rel is None:
                bad = f"member outside the submission folder {prefix!r} refused"
            if bad is None and n.endswith("/"):
                if rel == "" or (rel[:-1] in scenes and "/" not in rel[:-1]):
                    continue  # folder entries of the root or of a scene
                bad = "folder member refused (only <scene>/ folders, one level)"
            if bad:
                report.add(f"{n!r}: {bad}")
                continue
            mode = (info.external_attr >> 16) & 0o170000
            if mode == stat.S_IFLNK:
                report.add(f"{n}: symbolic link member refused")
            elif mode not in (0, stat.S_IFREG):
                report.add(f"{n}: special file member refused")
            elif info.flag_bits & 0x1:
                report.add(f"{n}: encrypted member refused")
            elif info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                report.add(f"{n}: compression method {info.compress_type} refused (stored or deflate only)")
            else:
                self.members.append(_Member(n, rel, info.file_size))
                self._info[n] = info
            spans.append((info.header_offset, info.header_offset + 30 + len(info.orig_filename.encode())
                          + info.compress_size, n))  # fmt: skip
        # Overlapping local entries are the trick of "non-recursive" zip bombs.
        spans.sort()
        for (_a0, a1, an), (b0, _b1, bn) in zip(spans, spans[1:], strict=False):
            if b0 < a1:
                report.add(f"{bn}: overlaps member {an} in the archive (zip bomb pattern) refused")

    @contextlib.contextmanager
    def open(self, m: _Member, cap: int) -> Iterator[_Capped]:
        with self.zf.open(self._info[m.name]) as f:
            yield _Capped(f, cap)

    def close(self):
        self.zf.close()


def _bad_member_name(n: str) -> str | None:
    if "\\" in n or "\x00" in n or ":" in n:
        return "backslash, NUL or colon in a member name refused"
    if n.startswith("/"):
        return "absolute member name refused (zip-slip)"
    if any(p in ("..", ".") for p in n.split("/")):
        return "'..' or '.' in a member name refused (zip-slip)"
    if "//" in n or n.count("/") > 2 + n.endswith("/"):
        return "member nested too deep refused (<scene>/<frame_id>.npy at most)"
    return None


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


# -- decoding ----------------------------------------------------------------------------------
def _read_exact(stream, n: int) -> bytes:
    chunks, left = [], n
    while left:
        b = stream.read(min(left, 1 << 20))
        if not b:
            break
        chunks.append(b)
        left -= len(b)
    return b"".join(chunks)


def _read_npy(stream, shape, limits: Limits) -> tuple[np.ndarray | None, str | None]:
    """Parse and check the header, then read exactly the data of ``shape`` float32."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(stream)
    except ValueError as e:
        return None, f"not a .npy file ({e})"
    try:
        if version == (1, 0):
            shp, fortran, dtype = fmt.read_array_header_1_0(stream, max_header_size=limits.npy_header_bytes)
        elif version == (2, 0):
            shp, fortran, dtype = fmt.read_array_header_2_0(stream, max_header_size=limits.npy_header_bytes)
        else:
            return None, f".npy format version {version} refused (1.0 or 2.0)"
    except Exception as e:  # any parse failure of untrusted bytes is a finding, not a crash
        return None, f"malformed .npy header ({type(e).__name__}: {e})"
    if dtype.hasobject:
        return None, f"object dtype {dtype} refused (a pickle, not numbers)"
    if dtype.fields is not None or dtype.shape != () or dtype.kind != "f" or dtype.itemsize != 4:
        return None, f"dtype {dtype.str} refused (float32 required)"
    if tuple(shp) != tuple(shape):
        return None, f"shape {tuple(shp)} refused (expected exactly {tuple(shape)})"
    n = int(np.prod(shape)) * 4
    data = _read_exact(stream, n)
    if len(data) != n:
        return None, f"truncated: {len(data)} of {n} data bytes"
    if stream.read(1):
        return None, "trailing bytes after the array data"
    a = np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    return np.ascontiguousarray(a, dtype=np.float32), None


def _png_check(data: bytes, shape) -> str | None:
    """Structure, CRCs and IHDR of a PNG before any decoding."""
    if not data.startswith(_PNG_SIG):
        return "not a PNG file"
    pos, first, ended = len(_PNG_SIG), True, False
    while pos < len(data):
        if pos + 8 > len(data):
            return "truncated PNG chunk header"
        length, ctype = struct.unpack(">I4s", data[pos : pos + 8])
        end = pos + 12 + length
        if length > 2**31 - 1 or end > len(data):
            return f"PNG chunk {ctype!r} runs past the end of the file"
        body = data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : end])
        if zlib.crc32(ctype + body) != crc:
            return f"PNG chunk {ctype!r}: bad CRC"
        if first:
            if ctype != b"IHDR" or length != 13:
                return "PNG does not start with an IHDR chunk"
            w, h, depth, color, comp, filt, inter = struct.unpack(">IIBBBBB", body)
            if (h, w) != tuple(shape):
                return f"PNG declares {h}x{w} pixels, expected exactly {shape[0]}x{shape[1]} (refused before decoding)"
            if depth != 16 or color != 0:
                return f"PNG is {depth}-bit colour type {color}; 16-bit greyscale required"
            if comp != 0 or filt != 0 or inter not in (0, 1):
                return "PNG IHDR has invalid compression/filter/interlace fields"
            first = False
        elif ctype not in _PNG_SAFE:
            return f"PNG chunk {ctype.decode('latin-1')!r} refused (compressed or unknown ancillary data)"
        pos = end
        if ctype == b"IEND":
            ended = True
            break
    if not ended:
        return "PNG has no IEND chunk (truncated)"
    if pos != len(data):
        return "trailing bytes after the PNG IEND chunk"
    return None


def _read_png(stream, shape, cap: int, scale: float | None) -> tuple[np.ndarray | None, str | None]:
    if scale is None:
        return None, "PNG prediction but submission.yaml declares no png_scale"
    data = _read_exact(stream, cap + 1)
    if len(data) > cap:
        raise _TooBig()
    bad = _png_check(data, shape)
    if bad:
        return None, bad
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.shape != tuple(shape):
        return None, "PNG does not decode to a single-channel uint16 image of the declared size"
    # Same arithmetic as uavid3d.store.decode_depth_png.
    return (img.astype(np.float32) / np.float32(scale)).astype(np.float32), None


def _value_problem(a: np.ndarray, kind: str | None) -> str | None:
    """NaN and Inf are always refused; negative values only for metric depth: scale- and
    shift-invariant outputs (MiDaS / Depth Anything, paper Eq. 1-2) are zero-median, so half
    their values are negative by construction."""
    nan = int(np.isnan(a).sum())
    inf = int(np.isinf(a).sum())
    neg = 0
    if kind == "metric-depth":
        with np.errstate(invalid="ignore"):
            neg = int((a < 0).sum())
    if nan or inf or neg:
        rule = "finite and >= 0 for metric depth" if kind == "metric-depth" else "finite"
        return f"{nan} NaN, {inf} Inf and {neg} negative values (predictions must be {rule})"
    return None


# -- submission.yaml -----------------------------------------------------------------------------
def _known_scaling() -> set[str]:
    """Method names of the scaling registry (the built-in list where it cannot be loaded)."""
    try:
        from ..scaling import list_methods

        return set(list_methods())
    except ImportError:
        return set(KNOWN_SCALING)


def _method_name(spec: str) -> str:
    """``name`` of a method spec ``name:key=value,...`` (as ``uavid3d evaluate`` takes them)."""
    return spec.split(":", 1)[0].strip()


def _parse_meta(text: bytes, report: ValidationReport) -> dict | None:
    import yaml

    try:
        s = text.decode("utf-8")
    except UnicodeDecodeError:
        report.add(f"{YAML_NAME}: not UTF-8 text")
        return None
    try:
        # Aliases can multiply a small document into a huge structure: refuse them outright.
        if any(isinstance(ev, yaml.AliasEvent) for ev in yaml.parse(s, Loader=yaml.SafeLoader)):
            report.add(f"{YAML_NAME}: YAML aliases refused")
            return None
        meta = yaml.safe_load(s)
    except yaml.YAMLError as e:
        report.add(f"{YAML_NAME}: not valid YAML ({str(e).splitlines()[0]})")
        return None
    if not isinstance(meta, dict):
        report.add(f"{YAML_NAME}: must be a mapping of keys to values")
        return None
    n0 = len(report.problems)
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        report.add(f"{YAML_NAME}: missing keys {missing}")
    unknown = sorted(str(k) for k in meta if k not in _REQUIRED + _OPTIONAL)
    if unknown:
        report.add(f"{YAML_NAME}: unknown keys {unknown} (known: {list(_REQUIRED + _OPTIONAL)})")
    for k in ("method", "model", "url", "description", "date"):
        if k in meta and not (isinstance(meta[k], str) and 0 < len(meta[k]) <= 2000):
            report.add(f"{YAML_NAME}: {k} must be a non-empty string")
    if "authors" in meta and not (isinstance(meta["authors"], str) or (
            isinstance(meta["authors"], list) and all(isinstance(a, str) for a in meta["authors"]))):  # fmt: skip
        report.add(f"{YAML_NAME}: authors must be a string or a list of strings")
    kind = meta.get("prediction_kind")
    if "prediction_kind" in meta and kind not in PREDICTION_KINDS:
        report.add(f"{YAML_NAME}: prediction_kind {kind!r} is not one of {list(PREDICTION_KINDS)}")
    sc = meta.get("scaling")
    if isinstance(sc, str):
        sc = meta["scaling"] = [sc]
    if "scaling" in meta:
        if not (isinstance(sc, list) and sc and all(isinstance(x, str) for x in sc)):
            report.add(f"{YAML_NAME}: scaling must be a non-empty list of method names")
        else:
            unknown_m = sorted({_method_name(x) for x in sc} - _known_scaling())
            if unknown_m:
                report.add(f"{YAML_NAME}: unknown scaling methods {unknown_m} (known: {sorted(_known_scaling())})")
    pv = meta.get("protocol_version")
    if "protocol_version" in meta and str(pv) != PROTOCOL_VERSION:
        report.add(f"{YAML_NAME}: protocol_version {pv!r} differs from this benchmark's {PROTOCOL_VERSION!r}")
    if "png_scale" in meta:
        v = meta["png_scale"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v < 1e9) or v != v:
            report.add(f"{YAML_NAME}: png_scale must be a positive number")
    if "resolution" in meta:
        r = meta["resolution"]
        if not (isinstance(r, list) and len(r) == 2 and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in r)):
            report.add(f"{YAML_NAME}: resolution must be [height, width] in pixels")
    return meta if len(report.problems) == n0 else None


# -- validation ----------------------------------------------------------------------------------
def validate(submission, data_root, *, split: str = "all", kind: str = "all", splits=None,
             limits: Limits = Limits(),
             sink: Callable[[str, str, np.ndarray], None] | None = None) -> ValidationReport:  # fmt: skip
    """Check a submission against the frames of ``data_root``; returns one report naming every
    problem. ``sink(scene, frame_id, float32 array)`` receives each valid frame while no
    problem is known yet (scoring uses it; it is not called for a failing submission's rest)."""
    path = Path(submission)
    report = ValidationReport(str(path))
    expected = expected_frames(data_root, split=split, kind=kind, splits=splits)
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


def _frame_cap(shape, ext: str) -> int:
    H, W = shape
    if ext == "npy":
        return H * W * 4 + 65536 + 16
    return int(1.1 * H * (2 * W + 1)) + 65536  # stored (uncompressed) deflate worst case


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
                meta = report.meta = _parse_meta(text, report)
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


def _read_member(src, m, cap, report) -> bytes | None:
    try:
        with src.open(m, cap) as f:
            return _read_exact(f, cap + 1)
    except _TooBig:
        report.add(f"{m.name}: over {cap} bytes; refused")
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
        report.add(f"{m.name}: unreadable ({e})")
    return None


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
        _h5_scan(h5py.h5g.open(h5file, b"/"), "", expected, datasets, report, budget)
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
                meta = report.meta = _parse_meta(text, report)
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


def _h5_scan(group, prefix: str, expected: _Expected, out: dict, report, budget: list) -> None:
    """Collect the datasets of ``group`` (root, or a ``/<scene>`` group) after checking every
    link and object with the low-level API; nothing is read."""
    import h5py

    for bname in list(group):
        budget[0] -= 1
        if budget[0] < 0:
            return
        name = bname.decode("utf-8", "replace")
        rel = f"{prefix}{name}"
        ltype = group.links.get_info(bname).type
        if ltype == h5py.h5l.TYPE_SOFT:
            report.add(f"/{rel}: soft link refused")
            continue
        if ltype == h5py.h5l.TYPE_EXTERNAL:
            report.add(f"/{rel}: external link (to another file) refused")
            continue
        if ltype != h5py.h5l.TYPE_HARD:
            report.add(f"/{rel}: user-defined link refused")
            continue
        obj = h5py.h5o.open(group, bname)
        otype = h5py.h5i.get_type(obj)
        if otype == h5py.h5i.GROUP and not prefix and name in expected.scenes:
            _h5_scan(obj, f"{name}/", expected, out, report, budget)
            continue
        if otype != h5py.h5i.DATASET:
            report.add(f"/{rel}: groups (other than /<scene>) and named types refused")
            continue
        bad = _h5_storage_problem(obj)
        if bad:
            report.add(f"/{rel}: {bad}")
            continue
        out[rel] = obj


def _h5_storage_problem(obj) -> str | None:
    import h5py

    dcpl = obj.get_create_plist()
    if dcpl.get_layout() == h5py.h5d.VIRTUAL:
        return "virtual dataset (maps other files) refused"
    if dcpl.get_external_count() > 0:
        return "external storage (data kept in another file) refused"
    for i in range(dcpl.get_nfilters()):
        code = dcpl.get_filter(i)[0]
        if code not in _H5_FILTERS:
            return f"HDF5 filter {code} refused (allowed: {sorted(_H5_FILTERS.values())})"
    return None


def _h5_yaml_bytes(obj, limits, report) -> bytes | None:
    import h5py

    tid = obj.get_type()
    cls, size = tid.get_class(), tid.get_size()
    shape = tuple(obj.shape)
    if cls == h5py.h5t.INTEGER and size == 1 and len(shape) == 1:
        n = shape[0]
        if n > limits.max_yaml_bytes:
            report.add(f"/{YAML_NAME}: {n} bytes, over the {limits.max_yaml_bytes} limit")
            return None
        buf = np.empty(n, np.uint8)
        obj.read(h5py.h5s.ALL, h5py.h5s.ALL, buf)
        return buf.tobytes()
    if cls == h5py.h5t.STRING and not tid.is_variable_str() and shape == () and size <= limits.max_yaml_bytes:
        buf = np.empty((), f"S{size}")
        obj.read(h5py.h5s.ALL, h5py.h5s.ALL, buf)
        return bytes(buf[()]).rstrip(b"\x00")
    report.add(f"/{YAML_NAME}: must be a 1-D uint8 dataset (or a fixed-length string) of the YAML text")
    return None


# -- writing (for submitters and tests) --------------------------------------------------------
def write_submission(out, predictions: dict[str, np.ndarray], meta: dict, *,
                     fmt: str = "npy") -> Path:  # fmt: skip
    """Write a well-formed submission: ``out`` a folder, ``*.zip`` or ``*.h5``; ``predictions``
    keyed by ``frame_id`` or ``"<scene>/<frame_id>"``; ``fmt`` ``npy`` (float32) or ``png``
    (uint16, value = round(prediction * meta['png_scale']))."""
    import yaml

    out = Path(out)
    ytext = yaml.safe_dump(meta, sort_keys=False).encode()

    def quantize(a):
        return np.clip(np.rint(np.asarray(a, np.float64) * meta["png_scale"]), 0, 65535).astype(np.uint16)

    def encode(a) -> tuple[str, bytes]:
        if fmt == "npy":
            b = io.BytesIO()
            np.save(b, np.asarray(a, np.float32), allow_pickle=False)
            return ".npy", b.getvalue()
        import cv2

        ok, buf = cv2.imencode(".png", quantize(a))
        if not ok:
            raise ValueError("PNG encoding failed")
        return ".png", buf.tobytes()

    if out.suffix.lower() == ".zip":
        with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr(YAML_NAME, ytext)
            for key, a in predictions.items():
                ext, data = encode(a)
                z.writestr(key + ext, data)
    elif out.suffix.lower() in (".h5", ".hdf5"):
        import h5py

        with h5py.File(out, "w") as f:
            f.create_dataset(YAML_NAME, data=np.frombuffer(ytext, np.uint8))
            for key, a in predictions.items():
                f.create_dataset(key, data=np.asarray(a, np.float32) if fmt == "npy" else quantize(a))
    else:
        out.mkdir(parents=True, exist_ok=True)
        (out / YAML_NAME).write_bytes(ytext)
        for key, a in predictions.items():
            ext, data = encode(a)
            (out / (key + ext)).parent.mkdir(parents=True, exist_ok=True)
            (out / (key + ext)).write_bytes(data)
    return out


# -- scoring -------------------------------------------------------------------------------------
def evaluate_submission(submission, data_root, out, *, methods=None, split: str = "all",
                        kind: str = "all", splits=None, limits: Limits = Limits(),
                        command: list[str] | None = None) -> dict:  # fmt: skip
    """Validate, then score through ``uavid3d evaluate``. Raises :class:`SubmissionError` (with
    the full report) when anything is wrong; nothing is scored then.

    The validated predictions are written to ``out/predictions/<scene>/<frame_id>.npy``
    (float32, a layout ``uavid3d evaluate --pred`` reads) and scored from there by
    :func:`uavid3d.evaluate.evaluate` with the submission's ``prediction_kind`` and ``scaling``
    (or ``methods``); ``out/submission.json`` records the report. Returns evaluate's summary
    (scene -> method -> metrics and counts); evaluate's files (summary.json, protocol.json, ...)
    land in ``out``.
    """
    import shutil
    import tempfile

    from ..store import atomic_write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".predictions.", dir=out))
    try:
        def sink(scene, fid, arr):
            # <scene>/<frame_id>.npy: unambiguous even where frame ids repeat across scenes.
            (tmp / scene).mkdir(exist_ok=True)
            np.save(tmp / scene / f"{fid}.npy", arr, allow_pickle=False)

        report = validate(submission, data_root, split=split, kind=kind, splits=splits,
                          limits=limits, sink=sink)  # fmt: skip
        if not report.ok:
            raise SubmissionError(report)
        meta = report.meta = report.meta or {}
        pred = out / "predictions"
        if pred.exists():
            shutil.rmtree(pred)
        os.replace(tmp, pred)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    atomic_write_json(out / "submission.json", report.to_json())
    from ..evaluate import evaluate

    use = list(methods) if methods else list(meta.get("scaling", []))
    cmd = command or ["uavid3d", "submit", "evaluate", str(submission), "--data", str(data_root),
                      "--out", str(out)] + (["--methods", *use] if methods else [])  # fmt: skip
    return evaluate(data_root, pred, use, out, pred_kind=meta.get("prediction_kind"), command=cmd)


# -- CLI -----------------------------------------------------------------------------------------
def register(sub) -> None:
    p = sub.add_parser("submit", help="validate or score a benchmark submission",
                       description="Validate an untrusted submission (folder, .zip or .h5) "
                       "and score it with `uavid3d evaluate`. Every problem is named in one report; "
                       "a submission with any problem is not scored.")  # fmt: skip
    ss = p.add_subparsers(dest="submit_command", metavar="ACTION")
    for name, helptext in (("validate", "check a submission and print the report"),
                           ("evaluate", "validate, then score with uavid3d evaluate")):  # fmt: skip
        a = ss.add_parser(name, help=helptext)
        a.add_argument("submission", metavar="SUBMISSION", help="folder, .zip or .h5")
        a.add_argument("--data", required=True, help="ground-truth dataset root")
        a.add_argument("--split", default="all", help="frames to cover: all (default), train, val, test")
        a.add_argument("--kind", default="all", choices=("dense", "sparse", "all"),
                       help="frame kinds to cover (default all, as uavid3d evaluate scores)")
        a.add_argument("--splits", help="folder of split frame lists")
        a.add_argument("--json", action="store_true", help="print the report as JSON")
        if name == "evaluate":
            a.add_argument("--out", required=True, help="results folder")
            a.add_argument("--methods", nargs="+", help="scaling methods (default: the submission's)")
        a.set_defaults(func=_main_validate if name == "validate" else _main_evaluate)
    p.set_defaults(func=lambda _args: _usage(p))


def _usage(parser) -> int:
    parser.print_help()
    return 2


def _print(report: ValidationReport, as_json: bool) -> None:
    print(json.dumps(report.to_json(), indent=2) if as_json else report.text())


def _main_validate(args) -> int:
    report = validate(args.submission, args.data, split=args.split, kind=args.kind, splits=args.splits)
    _print(report, args.json)
    return 0 if report.ok else 1


def _main_evaluate(args) -> int:
    try:
        evaluate_submission(args.submission, args.data, args.out, methods=args.methods,
                            split=args.split, kind=args.kind, splits=args.splits)  # fmt: skip
    except SubmissionError as e:
        _print(e.report, args.json)
        return 1
    print(f"scored; results in {args.out}")
    return 0
