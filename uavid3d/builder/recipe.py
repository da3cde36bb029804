"""Scene recipes: one YAML file per scene, validated with errors that name the file and the key.

A recipe says what a scene is made of and how to build it::

    format: 1
    scene: flat-urban                  # scene id (letters, digits, '-', '_')
    inputs: ../../data/flat-urban      # default for --inputs, relative to this file
    location:
      crs: EPSG:25832                  # projected metric CRS of the world frame
      global_shift: [563000, 5934000, 0]   # subtracted from CRS coordinates (or "auto")
      vertical_datum: DHHN2016         # height reference of world z
    sequences:
      - name: seq1
        images: sequences/seq1/Images  # an image folder ...
      - name: seq2
        video: videos/seq2.mp4         # ... or a video file (OpenCV)
        sample_fps: 5
        kind: dense
    frames: {size: [512, 1024], sample_fps: 2, source_fps: 25, kind: sparse}
    camera: {model: PINHOLE, params: [fx, fy, cx, cy], size: [H, W]}   # optional
    sfm: {preset: sequential-incremental, loop_closure: true}
    georef:
      gcp: {file: gcp_list.txt, vertical_datum: DHHN2016}
      flightlog: {files: "flightlog/{sequence}.csv", crs: EPSG:4326,
                  vertical_datum: ellipsoidal, height_offset_m: -40.0}
      lidar: {files: [lidar/*.laz], vertical_datum: DHHN2016, classes: [2, 6]}
    sparse: {min_track_length: 3, max_reproj_error: 1.5}
    dense: {preset: auto}              # MVS for the frames of kind dense (none: no MVS)
    masks: null                        # folder of per-frame masks, "{sequence}" expands
    depth_range: [30, 150]
    gdem: {files: [gdem/*.tif], vertical_datum: ellipsoidal}

A file may hold several scenes that share everything but their id and sequences (the
synthetic presets: one scene per flight area)::

    location: {...}
    georef: {...}
    scenes:
      - {scene: flat-urban-a, sequences: [{name: seq1, images: ...}, {name: seq2, images: ...}]}
      - {scene: flat-urban-b, sequences: [{name: seq3, images: ...}]}

Paths inside a recipe are relative to the inputs folder (``--inputs``, default the recipe's
``inputs:`` entry, itself relative to the recipe file). :func:`load_recipe` validates the
structure; :func:`check_inputs` opens the inputs (folders, image headers, LAS headers, the GCP
file's CRS line) and reports every problem naming the file.
"""

from __future__ import annotations

import dataclasses
import difflib
import glob
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from ..errors import InputError

__all__ = [
    "RecipeError",
    "Recipe",
    "Location",
    "Sequence",
    "Frames",
    "CameraSpec",
    "SfmSpec",
    "GeorefSpec",
    "GcpSpec",
    "FlightlogSpec",
    "LidarSpec",
    "SparseSpec",
    "GdemSpec",
    "load_recipe",
    "load_recipes",
    "parse_recipe",
    "parse_recipes",
    "check_inputs",
    "dump_recipe",
    "IMAGE_EXTENSIONS",
    "list_images",
]

FORMAT = 1
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class RecipeError(InputError):
    """A recipe is malformed, or an input it names is missing or unreadable."""


# -- schema ----------------------------------------------------------------------------------
# Each section is a dataclass; the validator below reads the type hints, so the schema is the
# dataclass itself (one place, no second description to keep in sync).


@dataclass
class Location:
    crs: str
    vertical_datum: str
    global_shift: Any = "auto"  # [x, y, z] or "auto" (rounded centre of the LiDAR/GCPs)


@dataclass
class Sequence:
    name: str
    images: str | None = None
    video: str | None = None
    source_fps: float | None = None  # frames per second of the source (videos: from the file)
    sample_fps: float | None = None  # None: the scene's frames.sample_fps
    step: int | None = None  # take every step-th source frame (instead of sample_fps)
    start: int = 0  # first source frame index
    stop: int | None = None  # last source frame index (exclusive)
    kind: Literal["dense", "sparse"] | None = None
    dense_every: int | None = None


@dataclass
class Frames:
    size: list[int] = field(default_factory=lambda: [512, 1024])  # H, W
    source_fps: float | None = None
    sample_fps: float | None = None  # None: every source frame
    step: int | None = None
    kind: Literal["dense", "sparse"] = "sparse"
    dense_every: int = 0  # > 0: every n-th sampled frame is dense, the others sparse
    max_frames: int | None = None  # per sequence, evenly spread (tests, previews)


@dataclass
class CameraSpec:
    model: str = "PINHOLE"  # COLMAP camera model name
    params: list[float] = field(default_factory=list)  # COLMAP order, at `size`
    size: list[int] | None = None  # H, W the params refer to (default: the source size)
    refine: bool = False


@dataclass
class SfmSpec:
    preset: str = "sequential-incremental"
    overlap: int | None = None
    loop_closure: bool | None = None
    num_threads: int | None = None
    max_image_size: int | None = None
    max_num_features: int | None = None
    first_octave: int | None = None
    estimate_affine_shape: bool | None = None
    camera_model: str | None = None
    camera_mode: Literal["single", "per_sequence"] | None = None
    retrieval_images: int | None = None
    min_num_inliers: int | None = None
    mapper: Literal["incremental", "global"] | None = None
    mapper_threads: int | None = None
    seed: int | None = None


@dataclass
class GcpSpec:
    file: str
    vertical_datum: str | None = None  # None: the scene's
    height_offset_m: float = 0.0  # added to GCP heights to reach the scene's datum
    max_reproj_error: float | None = None


@dataclass
class FlightlogSpec:
    files: str  # pattern with "{sequence}", e.g. flightlog/{sequence}.csv
    crs: str = "EPSG:4326"
    vertical_datum: str = "ellipsoidal"
    height_offset_m: float | None = None  # required when the datum differs from the scene's
    time_offset_s: float = 0.0


@dataclass
class LidarSpec:
    files: list[str]
    crs: str | None = None  # None: from the files' CRS VLR (must then match location.crs)
    vertical_datum: str | None = None
    height_offset_m: float = 0.0
    classes: list[int] | None = None  # stable classes for ICP, e.g. [2, 6]; None: all


@dataclass
class GeorefSpec:
    preset: str = "gcp-icp"
    gcp: GcpSpec | None = None
    flightlog: FlightlogSpec | None = None
    lidar: LidarSpec | None = None
    icp_voxels: list[float] | None = None
    sor_neighbors: int | None = None
    sor_std_ratio: float | None = None


@dataclass
class SparseSpec:
    min_track_length: int = 3
    max_reproj_error: float = 1.5
    window: list[int] = field(default_factory=lambda: [5, 7])
    rel_threshold: float = 0.04


@dataclass
class DenseSpec:
    # A conf of uavid3d.mvs.stage.CONFS: auto (CUDA PatchMatch where pycolmap has CUDA, else
    # the CPU plane sweep), cpu-planesweep, cpu-planesweep-fast, cuda-patchmatch; or none (no
    # dense stage: every frame keeps its sparse label).
    preset: str = "auto"
    num_sources: int | None = None  # source views per frame
    fusion_upsample: int | None = None  # 1: fuse at the image size (faster, less coverage)
    num_threads: int | None = None
    keep_intermediate: bool = False  # keep COLMAP's depth/normal maps and the raw fused cloud


@dataclass
class GdemSpec:
    files: list[str]
    vertical_datum: str = "ellipsoidal"
    # DEM height -> scene height (metres), stated explicitly because pyproj here has no geoid
    # grids (docs/conventions.md): e.g. -N for an ellipsoidal DEM and an orthometric scene.
    vertical_offset_m: float | None = None


@dataclass
class Recipe:
    scene: str
    location: Location
    sequences: list[Sequence]
    format: int = FORMAT
    description: str = ""
    inputs: str | None = None
    frames: Frames = field(default_factory=Frames)
    camera: CameraSpec | None = None
    sfm: SfmSpec = field(default_factory=SfmSpec)
    georef: GeorefSpec = field(default_factory=GeorefSpec)
    sparse: SparseSpec = field(default_factory=SparseSpec)
    dense: DenseSpec = field(default_factory=DenseSpec)
    masks: str | None = None
    depth_range: list[float] = field(default_factory=lambda: [30.0, 150.0])
    gdem: GdemSpec | None = None
    # Not part of the file: where it came from and the inputs folder it resolves against.
    path: Path | None = field(default=None, repr=False, compare=False)
    inputs_dir: Path | None = field(default=None, repr=False, compare=False)

    # -- paths -----------------------------------------------------------------------------
    def resolve(self, rel: str) -> Path:
        """A recipe path made absolute against the inputs folder."""
        p = Path(rel).expanduser()
        return p if p.is_absolute() else (self.inputs_dir or Path.cwd()) / p

    def resolve_glob(self, patterns: list[str]) -> list[Path]:
        """Files of a list of paths/patterns. A pattern matching nothing adds nothing; a plain
        path is kept even when missing (so the check names it); nothing at all -> the first."""
        out: list[Path] = []
        for pat in patterns:
            if glob.has_magic(pat):
                out += [Path(h) for h in sorted(glob.glob(str(self.resolve(pat))))]
            else:
                out.append(self.resolve(pat))
        return sorted(set(out)) if out else [self.resolve(patterns[0])] if patterns else []

    def seq_value(self, seq: Sequence, key: str):
        """A per-sequence setting, falling back to the scene's ``frames`` section."""
        v = getattr(seq, key)
        return getattr(self.frames, key) if v is None else v

    def to_dict(self) -> dict:
        """The recipe as it would be written (no ``path``/``inputs_dir``, no defaults dropped)."""
        d = dataclasses.asdict(self)
        d.pop("path")
        d.pop("inputs_dir")
        return d

    @property
    def name(self) -> str:
        return str(self.path) if self.path else "<recipe>"


# -- validation ------------------------------------------------------------------------------
def _suggest(key: str, known) -> str:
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
        return _section(tp, value, where, fname)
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


def _section(cls, data, where: str, fname: str):
    if not isinstance(data, dict):
        raise RecipeError(f"{fname}: '{where or 'recipe'}' must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in ("path", "inputs_dir")}
    prefix = f"{where}." if where else ""
    for key in data:
        if key not in fields:
            known = [prefix + k for k in fields]
            raise RecipeError(
                f"{fname}: unknown key '{prefix}{key}'" + _suggest(prefix + str(key), known)
            )
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(data[name], hints[name], prefix + name, fname)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise RecipeError(f"{fname}: missing required key '{prefix}{name}'")
    return cls(**kwargs)


def _check_semantics(r: Recipe, fname: str) -> None:
    def bad(key, msg):
        raise RecipeError(f"{fname}: '{key}' {msg}")

    if r.format != FORMAT:
        bad("format", f"must be {FORMAT} (this uavid3d reads recipe format {FORMAT})")
    if not _ID.match(r.scene):
        bad("scene", f"must be letters, digits, '-', '_' or '.', got {r.scene!r}")
    if not r.sequences:
        bad("sequences", "must list at least one sequence")
    names = set()
    for i, s in enumerate(r.sequences):
        key = f"sequences[{i}]"
        if not _ID.match(s.name):
            bad(f"{key}.name", f"must be letters, digits, '-', '_' or '.', got {s.name!r}")
        if s.name in names:
            bad(f"{key}.name", f"repeats sequence {s.name!r}")
        names.add(s.name)
        if (s.images is None) == (s.video is None):
            bad(key, "needs exactly one of 'images' (a folder) or 'video' (a file)")
        for k in ("sample_fps", "source_fps"):
            v = getattr(s, k)
            if v is not None and v <= 0:
                bad(f"{key}.{k}", f"must be positive, got {v}")
        if s.step is not None and s.step < 1:
            bad(f"{key}.step", f"must be >= 1, got {s.step}")
        if s.stop is not None and s.stop <= s.start:
            bad(f"{key}.stop", f"must be greater than start ({s.start}), got {s.stop}")
    if len(r.frames.size) != 2 or min(r.frames.size) < 16:
        bad("frames.size", f"must be [height, width] in pixels, got {r.frames.size}")
    if r.frames.dense_every < 0:
        bad("frames.dense_every", f"must be >= 0, got {r.frames.dense_every}")
    if len(r.depth_range) != 2 or not 0 <= r.depth_range[0] < r.depth_range[1]:
        bad("depth_range", f"must be [min, max] metres with 0 <= min < max, got {r.depth_range}")
    gs = r.location.global_shift
    if gs != "auto" and not (
        isinstance(gs, list) and len(gs) == 3 and all(isinstance(v, (int, float)) for v in gs)
    ):
        bad("location.global_shift", f"must be [x, y, z] or 'auto', got {gs!r}")
    if r.camera is not None:
        from .frames import CAMERA_MODEL_PARAMS

        m = r.camera.model
        if m not in CAMERA_MODEL_PARAMS:
            bad("camera.model", f"must be one of {sorted(CAMERA_MODEL_PARAMS)}, got {m!r}")
        if len(r.camera.params) != CAMERA_MODEL_PARAMS[m]:
            bad("camera.params", f"{m} takes {CAMERA_MODEL_PARAMS[m]} values, got {len(r.camera.params)}")
    from .georeg import PRESETS as GEOREG_PRESETS
    from .sfm import PRESETS as SFM_PRESETS

    if r.sfm.preset not in SFM_PRESETS:
        bad("sfm.preset", f"must be one of {sorted(SFM_PRESETS)}, got {r.sfm.preset!r}" + _suggest(r.sfm.preset, SFM_PRESETS))
    if r.georef.preset not in GEOREG_PRESETS:
        bad("georef.preset", f"must be one of {sorted(GEOREG_PRESETS)}, got {r.georef.preset!r}" + _suggest(r.georef.preset, GEOREG_PRESETS))
    from ..mvs.stage import CONFS as DENSE_CONFS

    if r.dense.preset != "none" and r.dense.preset not in DENSE_CONFS:
        known = [*sorted(DENSE_CONFS), "none"]
        bad("dense.preset", f"must be one of {known}, got {r.dense.preset!r}" + _suggest(r.dense.preset, known))
    for k in ("num_sources", "fusion_upsample", "num_threads"):
        v = getattr(r.dense, k)
        if v is not None and v < (0 if k == "num_threads" else 1):
            bad(f"dense.{k}", f"must be >= {0 if k == 'num_threads' else 1}, got {v}")
    g = r.georef
    if g.flightlog is not None and "{sequence}" not in g.flightlog.files and len(r.sequences) > 1:
        bad("georef.flightlog.files", "must contain '{sequence}' when the scene has several sequences")
    if g.flightlog is not None and g.flightlog.vertical_datum != r.location.vertical_datum and g.flightlog.height_offset_m is None:
        bad("georef.flightlog.height_offset_m",
            f"is required: the flight log's heights are {g.flightlog.vertical_datum}, the scene's "
            f"{r.location.vertical_datum} (give the geoid separation explicitly; no grid is guessed)")  # fmt: skip
    for key, spec in (("georef.gcp", g.gcp), ("georef.lidar", g.lidar)):
        if spec is not None and spec.vertical_datum not in (None, r.location.vertical_datum) and spec.height_offset_m == 0.0:
            bad(f"{key}.height_offset_m",
                f"is required: heights are {spec.vertical_datum}, the scene's {r.location.vertical_datum}")  # fmt: skip
    if g.lidar is None and g.preset != "none":
        bad("georef.lidar", f"is required by the georef preset {g.preset!r} (or use preset 'none')")
    if g.gcp is None and g.flightlog is None and g.preset != "none":
        bad("georef", "needs 'gcp' or 'flightlog' for the initial alignment (or preset 'none')")
    try:
        import pyproj

        crs = pyproj.CRS.from_user_input(r.location.crs)
    except Exception as e:  # pyproj raises CRSError, a plain Exception subclass
        raise RecipeError(f"{fname}: 'location.crs' is not a CRS pyproj knows: {r.location.crs!r} ({e})") from None
    if not crs.is_projected:
        bad("location.crs", f"must be a projected metric CRS (e.g. a UTM zone), got {crs.name}")


def parse_recipe(data, *, path: str | Path | None = None, inputs: str | Path | None = None) -> Recipe:
    """Validate a recipe mapping. ``path`` names it in messages and anchors ``inputs:``;
    ``inputs`` (e.g. ``--inputs``) overrides the recipe's own entry."""
    fname = str(path) if path is not None else "<recipe>"
    if data is None:
        raise RecipeError(f"{fname}: empty recipe")
    r = _section(Recipe, data, "", fname)
    _check_semantics(r, fname)
    r.path = Path(path) if path is not None else None
    base = Path(path).resolve().parent if path is not None else Path.cwd()
    if inputs is not None:
        r.inputs_dir = Path(inputs).expanduser().resolve()
    elif r.inputs is not None:
        p = Path(r.inputs).expanduser()
        r.inputs_dir = (p if p.is_absolute() else base / p).resolve()
    else:
        r.inputs_dir = base
    return r


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def parse_recipes(data, *, path: str | Path | None = None, inputs: str | Path | None = None) -> list[Recipe]:
    """A recipe file holds one scene, or several under ``scenes:`` (a list of per-scene
    entries, each at least ``scene`` and ``sequences``, merged over the file's other keys)."""
    fname = str(path) if path is not None else "<recipe>"
    if not isinstance(data, dict) or "scenes" not in data:
        return [parse_recipe(data, path=path, inputs=inputs)]
    known = [f.name for f in dataclasses.fields(Recipe) if f.name not in ("path", "inputs_dir")]
    for key in data:
        if key != "scenes" and key not in known:
            raise RecipeError(f"{fname}: unknown key '{key}'" + _suggest(str(key), known + ["scenes"]))
    scenes = data["scenes"]
    if not isinstance(scenes, list) or not scenes:
        raise RecipeError(f"{fname}: 'scenes' must be a non-empty list of scene entries")
    shared = {k: v for k, v in data.items() if k != "scenes"}
    out = []
    for i, entry in enumerate(scenes):
        if not isinstance(entry, dict):
            raise RecipeError(f"{fname}: 'scenes[{i}]' must be a mapping, got {entry!r}")
        for key in entry:
            if key not in known:
                raise RecipeError(f"{fname}: unknown key 'scenes[{i}].{key}'"
                                  + _suggest(f"scenes[{i}].{key}", [f"scenes[{i}].{k}" for k in known]))  # fmt: skip
        try:
            out.append(parse_recipe(_merge(shared, entry), path=path, inputs=inputs))
        except RecipeError as e:
            raise RecipeError(str(e).replace(f"{fname}: ", f"{fname}: scenes[{i}]: ", 1)) from None
    ids = [r.scene for r in out]
    dup = sorted({x for x in ids if ids.count(x) > 1})
    if dup:
        raise RecipeError(f"{fname}: scene {dup[0]!r} appears twice in 'scenes'")
    return out


def _read_yaml(path: Path):
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise RecipeError(f"{path}: recipe file not found") from None
    except OSError as e:
        raise RecipeError(f"{path}: cannot read the recipe ({e.strerror})") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        raise RecipeError(f"{path}{where}: not valid YAML ({getattr(e, 'problem', e)})") from None


def load_recipes(path: str | Path, *, inputs: str | Path | None = None) -> list[Recipe]:
    """Read and validate a recipe file: its scenes (structure only; see :func:`check_inputs`)."""
    path = Path(path)
    return parse_recipes(_read_yaml(path), path=path, inputs=inputs)


def load_recipe(path: str | Path, *, inputs: str | Path | None = None, scene: str | None = None) -> Recipe:
    """One scene of a recipe file (``scene`` picks it when the file holds several)."""
    recipes = load_recipes(path, inputs=inputs)
    if scene is not None:
        for r in recipes:
            if r.scene == scene:
                return r
        raise RecipeError(f"{path}: no scene {scene!r}; it holds {', '.join(r.scene for r in recipes)}")
    if len(recipes) > 1:
        raise RecipeError(f"{path}: holds {len(recipes)} scenes ({', '.join(r.scene for r in recipes)}); name one")
    return recipes[0]


def dump_recipe(recipe: Recipe | dict, path: str | Path, *, header: str = "") -> Path:
    """Write a recipe as YAML (atomic). Keys with ``None`` are left out."""
    from ..store import atomic_write_bytes

    d = recipe.to_dict() if isinstance(recipe, Recipe) else dict(recipe)

    def prune(x):
        if isinstance(x, dict):
            return {k: prune(v) for k, v in x.items() if v is not None}
        if isinstance(x, list):
            return [prune(v) for v in x]
        return x

    text = yaml.safe_dump(prune(d), sort_keys=False, default_flow_style=None, width=100)
    if header:
        text = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines()) + text
    atomic_write_bytes(path, text.encode())
    return Path(path)


# -- inputs ----------------------------------------------------------------------------------
def list_images(folder: Path) -> list[Path]:
    """Image files of a folder, sorted by name (hidden files skipped)."""
    return sorted(
        p for p in folder.iterdir()
        if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".") and p.is_file()
    )  # fmt: skip


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (UnidentifiedImageError, OSError) as e:
        raise RecipeError(f"{path}: not a readable image ({e})") from None


def _check_sequence(r: Recipe, i: int, s: Sequence, problems: list[str]) -> None:
    key = f"{r.name}: sequences[{i}] ({s.name})"
    if s.images is not None:
        folder = r.resolve(s.images)
        if not folder.is_dir():
            problems.append(f"{folder}: sequence folder not found ({key}.images)")
            return
        files = list_images(folder)
        if not files:
            problems.append(f"{folder}: no images ({', '.join(IMAGE_EXTENSIONS)}) in the sequence folder ({key})")
            return
        try:
            first = image_size(files[0])
        except RecipeError as e:
            problems.append(str(e))
            return
        for f in files[1:]:
            try:
                size = image_size(f)
            except RecipeError as e:
                problems.append(str(e))
                return
            if size != first:
                problems.append(
                    f"{f}: image is {size[0]}x{size[1]}, the first image of sequence {s.name} "
                    f"({files[0].name}) is {first[0]}x{first[1]}; a sequence needs one image size"
                )
                return
        if r.seq_value(s, "sample_fps") is not None and r.seq_value(s, "source_fps") is None:
            problems.append(f"{key}: 'sample_fps' needs 'source_fps' for an image folder (or use 'step')")
    else:
        path = r.resolve(s.video)
        if not path.is_file():
            problems.append(f"{path}: video file not found ({key}.video)")
            return
        import cv2

        cap = cv2.VideoCapture(str(path))
        ok = cap.isOpened() and cap.grab()
        cap.release()
        if not ok:
            problems.append(f"{path}: OpenCV cannot read this video ({key}.video)")


def check_inputs(r: Recipe) -> list[str]:
    """Open every input the recipe names, cheaply (headers only). Returns the problems, each
    naming the file; empty when the recipe can be built."""
    problems: list[str] = []
    if r.inputs_dir is None or not r.inputs_dir.is_dir():
        return [f"{r.inputs_dir}: inputs folder not found ({r.name}: 'inputs' or --inputs)"]
    for i, s in enumerate(r.sequences):
        _check_sequence(r, i, s, problems)
    g = r.georef
    if g.lidar is not None:
        from .georeg import lidar_crs

        for p in r.resolve_glob(g.lidar.files):
            try:
                crs = lidar_crs(p)
            except InputError as e:
                problems.append(str(e))
                continue
            want = g.lidar.crs or r.location.crs
            if crs is None and g.lidar.crs is None:
                problems.append(f"{p}: LAS file has no CRS VLR; set 'georef.lidar.crs' in {r.name}")
            elif crs is not None and not _same_crs(crs, want):
                problems.append(f"{p}: LAS CRS is {crs.name}, the recipe expects {want}")
    if g.gcp is not None:
        from .georeg import read_gcp_file

        try:
            gcps = read_gcp_file(r.resolve(g.gcp.file))
            if not _same_crs(gcps.crs, r.location.crs):
                problems.append(
                    f"{r.resolve(g.gcp.file)}: line 1: GCP CRS is {gcps.crs.name}, the scene's "
                    f"CRS is {r.location.crs} (location.crs in {r.name})"
                )
        except InputError as e:
            problems.append(str(e))
    if g.flightlog is not None:
        for s in r.sequences:
            p = r.resolve(g.flightlog.files.format(sequence=s.name))
            if not p.is_file():
                problems.append(f"{p}: flight log not found (georef.flightlog.files in {r.name})")
    if r.gdem is not None:
        for p in r.resolve_glob(r.gdem.files):
            if not p.is_file():
                problems.append(f"{p}: GDEM file not found (gdem.files in {r.name})")
    if r.masks is not None:
        for s in r.sequences:
            p = r.resolve(r.masks.format(sequence=s.name))
            if not p.is_dir():
                problems.append(f"{p}: mask folder not found (masks in {r.name})")
    return problems


def _same_crs(a, b) -> bool:
    import pyproj

    a = a if isinstance(a, pyproj.CRS) else pyproj.CRS.from_user_input(a)
    b = b if isinstance(b, pyproj.CRS) else pyproj.CRS.from_user_input(b)
    if a.is_compound:  # a LAS VLR often carries horizontal + vertical; compare the horizontal
        a = a.sub_crs_list[0]
    if b.is_compound:
        b = b.sub_crs_list[0]
    return a.equals(b, ignore_axis_order=True)


def require_inputs(r: Recipe) -> None:
    """:func:`check_inputs`, raising the first problem (with a count of the others)."""
    problems = check_inputs(r)
    if problems:
        more = f" (and {len(problems) - 1} more problems: uavid3d recipes check {r.name})" if len(problems) > 1 else ""
        raise RecipeError(problems[0] + more)
