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
        labels: sequences/seq1/Labels  # UAVid colour labels (default: Labels/ beside Images/)
      - name: seq2
        video: videos/seq2.mp4         # ... or a video file (OpenCV)
        sample_fps: 5
        kind: dense
    frames: {size: [512, 1024], sample_fps: 2, source_fps: 25, kind: sparse}
    camera: {model: PINHOLE, params: [fx, fy, cx, cy], size: [H, W]}   # optional
    sfm: {preset: sequential-incremental, loop_closure: true}   # pose_priors: auto (the flight log, if any)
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
structure (:mod:`.validate`); :func:`.inputs.check_inputs` opens the inputs (folders, image
headers, LAS headers, the GCP file's CRS line) and reports every problem naming the file.
"""

from __future__ import annotations

import dataclasses
import glob
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from .common import RecipeError
from .sparse import confs as _sparse_confs
from .validate import FORMAT, check_semantics, check_stated, section, suggest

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
    "GeoQaSpec",
    "FlightlogSpec",
    "LidarSpec",
    "SparseSpec",
    "GdemSpec",
    "load_recipe",
    "load_recipes",
    "parse_recipe",
    "parse_recipes",
    "dump_recipe",
]

_SPARSE = _sparse_confs["default"]
# What a folder named in ``georef.lidar.files`` / ``gdem.files`` stands for.
FOLDER_EXTENSIONS = (".las", ".laz", ".tif", ".tiff", ".vrt")


# -- schema ----------------------------------------------------------------------------------
# Each section is a dataclass; the validator (:mod:`.validate`) reads the type hints, so the
# schema is the dataclass itself (one place, no second description to keep in sync).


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
    # Folder of UAVid colour label PNGs, matched to frames by file name; None: the "Labels"
    # folder beside the images folder (UAVid's layout) when there is one; "none": no labels.
    labels: str | None = None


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
    matcher: Literal["exact", "colmap"] | None = None
    mapper: Literal["incremental", "global"] | None = None
    mapper_threads: int | None = None
    seed: int | None = None
    pose_priors: Literal["auto", "flightlog", "none"] | None = None
    prior_sigma_m: list[float] | None = None
    prior_ransac_m: float | None = None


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
class GeoQaSpec:
    """Bounds of the geometry gate; None: the default of uavid3d.builder.georeg_qa.QA_DEFAULTS
    (docs/conventions.md, "Geometry QA")."""

    lidar_offset_m: float | None = None  # any frame: median signed point-to-plane distance, stable classes
    gcp_rmse_m: float | None = None  # per sequence: GCP reprojection errors on the ground (m)
    gcp_frame_px: float | None = None  # any frame: median reprojection error of its GCPs (px)
    flightlog_max_m: float | None = None  # any frame, horizontal or vertical (bias removed)
    min_gcps: int | None = None  # fewer GCPs: no GCP bound and no GCP bundle adjustment
    camera_sigma_m: float | None = None  # any frame: GCP-limited camera-centre sigma (default: not gated)
    min_registered_fraction: float | None = None  # per sequence: registered / sampled frames


@dataclass
class GeorefSpec:
    preset: str = "gcp-icp"
    gcp: GcpSpec | None = None
    flightlog: FlightlogSpec | None = None
    lidar: LidarSpec | None = None
    qa: GeoQaSpec = field(default_factory=GeoQaSpec)
    icp_voxels: list[float] | None = None
    sor_neighbors: int | None = None
    sor_std_ratio: float | None = None
    # The final gauge: "gcp" (the GCPs alone, the preset's default) or "joint" (GCPs and LiDAR).
    gauge: Literal["joint", "gcp"] | None = None


@dataclass
class SparseSpec:
    # Defaults: the sparse stage's own (uavid3d.builder.sparse.confs["default"]).
    min_track_length: int = _SPARSE["min_track_length"]
    max_reproj_error: float = _SPARSE["max_reproj_error"]
    window: list[int] = field(default_factory=lambda: list(_SPARSE["window"]))
    rel_threshold: float = _SPARSE["rel_threshold"]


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
        path is kept even when missing (so the check names it); a folder gives its LiDAR and
        DEM files (``FOLDER_EXTENSIONS``: tiles as states publish them); nothing at all -> the
        first."""
        out: list[Path] = []
        for pat in patterns:
            if glob.has_magic(pat):
                out += [Path(h) for h in sorted(glob.glob(str(self.resolve(pat))))]
            elif self.resolve(pat).is_dir():
                found = [q for q in sorted(self.resolve(pat).iterdir())
                         if q.is_file() and q.suffix.lower() in FOLDER_EXTENSIONS]  # fmt: skip
                out += found or [self.resolve(pat)]  # an empty folder: kept, so the check names it
            else:
                out.append(self.resolve(pat))
        return sorted(set(out)) if out else [self.resolve(patterns[0])] if patterns else []

    def labels_dir(self, seq: Sequence) -> Path | None:
        """The sequence's label folder (:attr:`Sequence.labels`), or None when it has none."""
        if seq.labels is not None:
            return None if seq.labels == "none" else self.resolve(seq.labels.format(sequence=seq.name))
        d = self.resolve(seq.images if seq.images is not None else seq.video).parent / "Labels"
        return d if d.is_dir() else None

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


def parse_recipe(data, *, path: str | Path | None = None, inputs: str | Path | None = None) -> Recipe:
    """Validate a recipe mapping. ``path`` names it in messages and anchors ``inputs:``;
    ``inputs`` (e.g. ``--inputs``) overrides the recipe's own entry."""
    fname = str(path) if path is not None else "<recipe>"
    if data is None:
        raise RecipeError(f"{fname}: empty recipe")
    r = section(Recipe, data, "", fname)
    check_semantics(r, fname)
    check_stated(data, r, fname)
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
            raise RecipeError(f"{fname}: unknown key '{key}'" + suggest(str(key), known + ["scenes"]))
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
                                  + suggest(f"scenes[{i}].{key}", [f"scenes[{i}].{k}" for k in known]))  # fmt: skip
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
    """Read and validate a recipe file: its scenes (structure only; see :func:`.inputs.check_inputs`)."""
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
