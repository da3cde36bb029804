"""The submission format: the keys of ``submission.yaml`` and their checks, the names of
prediction files, the value rules of a prediction, and a writer of well-formed submissions
(for submitters and tests). The containers and decoders are in
:mod:`uavid3d.bench.submission_io`; validation as a whole in :mod:`uavid3d.bench.submission`.
"""

from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..scaling.base import PRED_KINDS

if TYPE_CHECKING:
    from .submission import ValidationReport

__all__ = ["PREDICTION_KINDS", "YAML_NAME", "parse_meta", "write_submission"]

# The kinds ``uavid3d evaluate`` takes, in the (sorted) order messages list them.
PREDICTION_KINDS = tuple(sorted(PRED_KINDS))
YAML_NAME = "submission.yaml"
_REQUIRED = ("method", "model", "prediction_kind", "scaling", "protocol_version")
_OPTIONAL = ("png_scale", "resolution", "authors", "url", "description", "date",
             "model_revision", "device", "precision")
_FRAME_RE = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]{0,127})\.(npy|png)$")
_TOKEN_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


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


def _scaling_problems(sc, kind, protocol) -> list[str]:
    """The requested methods must be names of the benchmark protocol (no ``name:key=value``
    specs: the benchmark, not the submitter, sets parameters and calibration); ``none`` keeps
    the scale of metric predictions only."""
    problems = [f"{YAML_NAME}: {p}" for p in protocol.check_names(sc)]
    if "none" in sc and kind in PREDICTION_KINDS and kind != "metric-depth":
        problems.append(f"{YAML_NAME}: scaling 'none' keeps the scale of metric-depth predictions; "
                        f"a {kind} prediction has none to keep")  # fmt: skip
    return problems


def parse_meta(text: bytes, report: ValidationReport, protocol=None) -> dict | None:
    """The checked ``submission.yaml`` mapping, or None after adding its problems to ``report``;
    ``protocol``: the :class:`~uavid3d.bench.protocol.BenchProtocol` (default: the repository's)."""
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
    if protocol is None:
        from .protocol import load_protocol

        protocol = load_protocol()
    n0 = len(report.problems)
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        report.add(f"{YAML_NAME}: missing keys {missing}")
    unknown = sorted(str(k) for k in meta if k not in _REQUIRED + _OPTIONAL)
    if unknown:
        report.add(f"{YAML_NAME}: unknown keys {unknown} (known: {list(_REQUIRED + _OPTIONAL)})")
    for k in ("method", "model", "url", "description", "date", "model_revision", "device",
              "precision"):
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
            for p in _scaling_problems(sc, kind, protocol):
                report.add(p)
    pv = meta.get("protocol_version")
    if "protocol_version" in meta and str(pv) != protocol.version:
        report.add(f"{YAML_NAME}: protocol_version {pv!r} differs from this benchmark's {protocol.version!r}")
    if "png_scale" in meta:
        v = meta["png_scale"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v < 1e9) or v != v:
            report.add(f"{YAML_NAME}: png_scale must be a positive number")
    if "resolution" in meta:
        r = meta["resolution"]
        if not (isinstance(r, list) and len(r) == 2 and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in r)):
            report.add(f"{YAML_NAME}: resolution must be [height, width] in pixels")
    return meta if len(report.problems) == n0 else None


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
