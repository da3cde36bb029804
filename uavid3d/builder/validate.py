"""Recipe validation: the structure (each section is a dataclass of :mod:`.recipe`; the
checker reads its type hints, so the schema has one description) and the rules between keys,
with errors that name the file and the dotted key."""

from __future__ import annotations

import dataclasses
import difflib
import re
import types
import typing
from typing import Any, Literal

from .common import RecipeError

__all__ = ["FORMAT", "suggest", "section", "check_semantics", "check_stated"]

FORMAT = 1
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


# -- structure -------------------------------------------------------------------------------
def suggest(key: str, known) -> str:
    close = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _typename(tp) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " or ".join(repr(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return " or ".join(_typename(a) for a in args)
    if origin is list:
        return f"a list of {_typename(typing.get_args(tp)[0])}"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    return {str: "a string", int: "an integer", float: "a number", bool: "true or false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _convert(value, tp, where: str, fname: str):
    """Check ``value`` against the type hint ``tp``; return it converted. ``where`` is the
    dotted key used in messages."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, where, fname)
            except RecipeError as e:
                errors.append(e)
        if len(errors) == 1:
            raise errors[0]
        raise RecipeError(f"{fname}: '{where}' must be {_typename(tp)}, got {value!r}")
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise RecipeError(f"{fname}: '{where}' must be {_typename(tp)}, got {value!r}")
        return value
    if origin is list:
        (inner,) = typing.get_args(tp)
        if isinstance(value, (str, int, float)) and inner is str:
            value = [value]  # a single path where a list is expected
        if not isinstance(value, list):
            raise RecipeError(f"{fname}: '{where}' must be {_typename(tp)}, got {value!r}")
        return [_convert(v, inner, f"{where}[{i}]", fname) for i, v in enumerate(value)]
    if dataclasses.is_dataclass(tp):
        return section(tp, value, where, fname)
    if tp is bool:
        if not isinstance(value, bool):
            raise RecipeError(f"{fname}: '{where}' must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise RecipeError(f"{fname}: '{where}' must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RecipeError(f"{fname}: '{where}' must be a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise RecipeError(f"{fname}: '{where}' must be a string, got {value!r}")
        return str(value)
    raise TypeError(f"schema type {tp} not handled")  # a bug in the schema, not in the file


def section(cls, data, where: str, fname: str):
    if not isinstance(data, dict):
        raise RecipeError(f"{fname}: '{where or 'recipe'}' must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in ("path", "inputs_dir")}
    prefix = f"{where}." if where else ""
    for key in data:
        if key not in fields:
            known = [prefix + k for k in fields]
            raise RecipeError(
                f"{fname}: unknown key '{prefix}{key}'" + suggest(prefix + str(key), known)
            )
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(data[name], hints[name], prefix + name, fname)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise RecipeError(f"{fname}: missing required key '{prefix}{name}'")
    return cls(**kwargs)


# -- rules between keys ----------------------------------------------------------------------
def _bad(fname: str, key: str, msg: str):
    raise RecipeError(f"{fname}: '{key}' {msg}")


def _check_sequences(r, fname: str) -> None:
    if not r.sequences:
        _bad(fname, "sequences", "must list at least one sequence")
    names = set()
    for i, s in enumerate(r.sequences):
        key = f"sequences[{i}]"
        if not _ID.match(s.name):
            _bad(fname, f"{key}.name", f"must be letters, digits, '-', '_' or '.', got {s.name!r}")
        if s.name in names:
            _bad(fname, f"{key}.name", f"repeats sequence {s.name!r}")
        names.add(s.name)
        if (s.images is None) == (s.video is None):
            _bad(fname, key, "needs exactly one of 'images' (a folder) or 'video' (a file)")
        for k in ("sample_fps", "source_fps"):
            v = getattr(s, k)
            if v is not None and v <= 0:
                _bad(fname, f"{key}.{k}", f"must be positive, got {v}")
        if s.step is not None and s.step < 1:
            _bad(fname, f"{key}.step", f"must be >= 1, got {s.step}")
        if s.stop is not None and s.stop <= s.start:
            _bad(fname, f"{key}.stop", f"must be greater than start ({s.start}), got {s.stop}")


def _check_frames(r, fname: str) -> None:
    if len(r.frames.size) != 2 or min(r.frames.size) < 16:
        _bad(fname, "frames.size", f"must be [height, width] in pixels, got {r.frames.size}")
    if r.frames.dense_every < 0:
        _bad(fname, "frames.dense_every", f"must be >= 0, got {r.frames.dense_every}")
    if len(r.depth_range) != 2 or not 0 <= r.depth_range[0] < r.depth_range[1]:
        _bad(fname, "depth_range", f"must be [min, max] metres with 0 <= min < max, got {r.depth_range}")
    gs = r.location.global_shift
    if gs != "auto" and not (isinstance(gs, list) and len(gs) == 3 and all(isinstance(v, (int, float)) for v in gs)):
        _bad(fname, "location.global_shift", f"must be [x, y, z] or 'auto', got {gs!r}")
    if r.camera is not None:
        from .frames import CAMERA_MODEL_PARAMS

        m = r.camera.model
        if m not in CAMERA_MODEL_PARAMS:
            _bad(fname, "camera.model", f"must be one of {sorted(CAMERA_MODEL_PARAMS)}, got {m!r}")
        if len(r.camera.params) != CAMERA_MODEL_PARAMS[m]:
            _bad(fname, "camera.params", f"{m} takes {CAMERA_MODEL_PARAMS[m]} values, got {len(r.camera.params)}")


def _check_preset(fname: str, key: str, value: str, known: list[str]) -> None:
    if value not in known:
        _bad(fname, key, f"must be one of {known}, got {value!r}" + suggest(value, known))


def _check_presets(r, fname: str) -> None:
    from ..mvs.stage import CONFS as DENSE_CONFS
    from .georeg import PRESETS as GEOREG_PRESETS
    from .sfm import PRESETS as SFM_PRESETS

    _check_preset(fname, "sfm.preset", r.sfm.preset, sorted(SFM_PRESETS))
    _check_preset(fname, "georef.preset", r.georef.preset, sorted(GEOREG_PRESETS))
    if r.dense.preset != "none":
        _check_preset(fname, "dense.preset", r.dense.preset, [*sorted(DENSE_CONFS), "none"])
    for k in ("num_sources", "fusion_upsample", "num_threads"):
        v = getattr(r.dense, k)
        least = 0 if k == "num_threads" else 1
        if v is not None and v < least:
            _bad(fname, f"dense.{k}", f"must be >= {least}, got {v}")


def _check_template(fname: str, key: str, value: str | None) -> None:
    """A path with ``{sequence}`` in it: any other field in braces is a typo."""
    if value is None:
        return
    try:
        value.format(sequence="x")
    except (KeyError, IndexError, ValueError) as e:
        what = f"{{{e.args[0]}}}" if isinstance(e, KeyError) else str(e)
        _bad(fname, key, f"may hold only '{{sequence}}' in braces, got {value!r} ({what})")


def _check_georef(r, fname: str) -> None:
    g, datum = r.georef, r.location.vertical_datum
    _check_template(fname, "masks", r.masks)
    for i, seq in enumerate(r.sequences):
        _check_template(fname, f"sequences[{i}].labels", seq.labels)
    if g.flightlog is not None:
        _check_template(fname, "georef.flightlog.files", g.flightlog.files)
    if g.flightlog is not None and "{sequence}" not in g.flightlog.files and len(r.sequences) > 1:
        _bad(fname, "georef.flightlog.files", "must contain '{sequence}' when the scene has several sequences")
    if g.flightlog is not None and g.flightlog.vertical_datum != datum and g.flightlog.height_offset_m is None:
        _bad(fname, "georef.flightlog.height_offset_m",
             f"is required: the flight log's heights are {g.flightlog.vertical_datum}, the scene's "
             f"{datum} (give the geoid separation explicitly; no grid is guessed)")  # fmt: skip
    for key, spec in (("georef.gcp", g.gcp), ("georef.lidar", g.lidar)):
        if spec is not None and spec.vertical_datum not in (None, datum) and spec.height_offset_m == 0.0:
            _bad(fname, f"{key}.height_offset_m", f"is required: heights are {spec.vertical_datum}, the scene's {datum}")
    if g.lidar is None and g.preset != "none":
        _bad(fname, "georef.lidar", f"is required by the georef preset {g.preset!r} (or use preset 'none')")
    if g.gcp is None and g.flightlog is None and g.preset != "none":
        _bad(fname, "georef", "needs 'gcp' or 'flightlog' for the initial alignment (or preset 'none')")


def _check_crs(r, fname: str) -> None:
    try:
        import pyproj

        crs = pyproj.CRS.from_user_input(r.location.crs)
    except Exception as e:  # pyproj raises CRSError, a plain Exception subclass
        raise RecipeError(f"{fname}: 'location.crs' is not a CRS pyproj knows: {r.location.crs!r} ({e})") from None
    if not crs.is_projected:
        _bad(fname, "location.crs", f"must be a projected metric CRS (e.g. a UTM zone), got {crs.name}")


def check_semantics(r, fname: str) -> None:
    """The rules a parsed recipe must meet beyond its types; raises the first one broken."""
    if r.format != FORMAT:
        _bad(fname, "format", f"must be {FORMAT} (this uavid3d reads recipe format {FORMAT})")
    if not _ID.match(r.scene):
        _bad(fname, "scene", f"must be letters, digits, '-', '_' or '.', got {r.scene!r}")
    _check_sequences(r, fname)
    _check_frames(r, fname)
    _check_presets(r, fname)
    _check_georef(r, fname)
    _check_crs(r, fname)


def check_stated(data: dict, r, fname: str) -> None:
    """Keys that must be written out, not left to their defaults: the altitude datum of a DJI
    ``.SRT`` flight record (DJI writes ``abs_alt`` above the WGS84 ellipsoid on some drones,
    above EGM96 mean sea level on others; docs/conventions.md, "Flight records")."""
    fl = r.georef.flightlog
    if fl is None or not fl.files.lower().endswith(".srt"):
        return
    raw = (data.get("georef") or {}).get("flightlog") or {}
    if "vertical_datum" not in raw:
        _bad(fname, "georef.flightlog.vertical_datum",
             "must be stated for a DJI .SRT flight record: its abs_alt is above the WGS84 "
             "ellipsoid on some drones, above EGM96 (mean sea level) on others")  # fmt: skip
