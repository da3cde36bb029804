"""Reading an untrusted submission's containers and files without trusting them: folders
(regular files only, ``O_NOFOLLOW``), zip archives (member by member, never extracted, capped),
``.npy`` headers parsed with ``numpy.lib.format``, PNG structure checked before decoding, and
HDF5 inspected with the low-level API. Every reader reports a problem as a finding (a string or
a ``report.add``), never by trusting the bytes; :mod:`uavid3d.bench.submission` puts them together.
"""

from __future__ import annotations

import contextlib
import os
import stat
import struct
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .submission_format import _TOKEN_RE, YAML_NAME

if TYPE_CHECKING:
    from .submission import ValidationReport

__all__ = ["Limits"]

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_HDF5_SIG = b"\x89HDF\r\n\x1a\n"
# Ancillary PNG chunks that decoders never inflate; anything else beyond IHDR/IDAT/IEND is refused.
_PNG_SAFE = {b"IHDR", b"IDAT", b"IEND", b"tEXt", b"pHYs", b"gAMA", b"sBIT", b"tIME", b"bKGD",
             b"cHRM", b"sRGB"}  # fmt: skip
_H5_FILTERS = {1: "deflate", 2: "shuffle", 3: "fletcher32", 32000: "lzf"}


@dataclass(frozen=True)
class Limits:
    """Caps on what a submission may make us read. Per-frame caps follow from the expected
    shape; these bound everything else."""

    max_yaml_bytes: int = 64 * 1024
    max_pixels: int = 4096 * 4096  # per frame, also bounds the declared resolution
    max_extra_members: int = 16  # members beyond the expected frames + yaml
    max_total_bytes: int = 64 * 1024**3
    npy_header_bytes: int = 10_000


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
            elif st.st_nlink > 1:
                # A hard link is another name of a file elsewhere (the GT, a server file).
                report.add(f"{rel}: file with {st.st_nlink} hard links refused")
            else:
                self.members.append(_Member(rel, rel, st.st_size))

    @contextlib.contextmanager
    def open(self, m: _Member, cap: int) -> Iterator[_Capped]:
        fd = os.open(self.path / m.rel, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        with os.fdopen(fd, "rb") as f:
            st = os.fstat(f.fileno())
            if not stat.S_ISREG(st.st_mode) or st.st_nlink > 1:
                raise OSError("not a regular file with one link")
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


def _read_exact(stream, n: int) -> bytes:
    chunks, left = [], n
    while left:
        b = stream.read(min(left, 1 << 20))
        if not b:
            break
        chunks.append(b)
        left -= len(b)
    return b"".join(chunks)


def _read_member(src, m, cap, report) -> bytes | None:
    try:
        with src.open(m, cap) as f:
            return _read_exact(f, cap + 1)
    except _TooBig:
        report.add(f"{m.name}: over {cap} bytes; refused")
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
        report.add(f"{m.name}: unreadable ({e})")
    return None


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


def _frame_cap(shape, ext: str) -> int:
    H, W = shape
    if ext == "npy":
        return H * W * 4 + 65536 + 16
    return int(1.1 * H * (2 * W + 1)) + 65536  # stored (uncompressed) deflate worst case


def _h5_scan(group, prefix: str, scenes: set[str], out: dict, report, budget: list) -> None:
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
        if otype == h5py.h5i.GROUP and not prefix and name in scenes:
            _h5_scan(obj, f"{name}/", scenes, out, report, budget)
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


def h5_chunk_problem(obj, max_bytes: int) -> str | None:
    """Why reading dataset ``obj`` could make HDF5 allocate more than ``max_bytes`` (one
    frame), checked from its layout and chunk index before any read: a chunk is inflated
    whole, so a 96x192 frame in one 3.8 GiB deflate chunk is a decompression bomb."""
    import math

    import h5py

    dcpl = obj.get_create_plist()
    if dcpl.get_layout() != h5py.h5d.CHUNKED:
        return None  # contiguous / compact: exactly the dataset's bytes
    chunk, shape = tuple(dcpl.get_chunk()), tuple(obj.shape)
    raw = math.prod(chunk) * obj.get_type().get_size()
    if len(chunk) != len(shape) or any(c > max(s, 1) for c, s in zip(chunk, shape, strict=True)) or raw > max_bytes:
        return f"HDF5 chunk shape {chunk} ({raw} bytes) exceeds the frame {shape}; refused unread"
    n = obj.get_num_chunks()
    if n > math.prod(math.ceil(s / c) for s, c in zip(shape, chunk, strict=True)):
        return f"HDF5 dataset declares {n} chunks, more than its shape {shape} holds; refused"
    cap = raw + raw // 100 + 4096  # deflate's worst-case growth, fletcher32's 4 bytes
    for i in range(n):
        if obj.get_chunk_info(i).size > cap:
            return f"HDF5 chunk {i} declares {obj.get_chunk_info(i).size} stored bytes, over {cap}; refused"
    return None


def _h5_yaml_bytes(obj, limits, report) -> bytes | None:
    import h5py

    bad = h5_chunk_problem(obj, limits.max_yaml_bytes)
    if bad:
        report.add(f"/{YAML_NAME}: {bad}")
        return None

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
