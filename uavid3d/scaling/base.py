"""What every scale-recovery method shares: the :class:`Frame` it gets, the :class:`ScaleResult`
it returns, the calibration file, the protocol's disparity -> depth policy, and the registry.

A method turns a relative prediction ``rel`` (H, W) at the frame's size into metric z-depth.
Methods that fit in disparity space (all but ``reference-median``) return ``s * rel + t``
inverted; an aligned disparity <= 0 (or non-finite) becomes ``1 / max_depth`` of the frame's
depth range, the benchmark's policy (docs/protocol.md), so ``depth`` is always positive and
finite; the evaluator clamps it to the range afterwards.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError

__all__ = [
    "Frame",
    "semantic_ground",
    "ScaleResult",
    "Method",
    "Calibration",
    "load_calibration",
    "CALIBRATION_FORMAT",
    "PRED_KINDS",
    "DISPARITY_POLICY",
    "aligned_to_depth",
    "to_disparity",
    "frame_disparity",
    "frame_valid_gt",
    "frame_agl",
    "register_method",
    "get_method",
    "list_methods",
    "method_info",
    "is_offline",
    "MethodInfo",
    "parse_method_spec",
]

PRED_KINDS = ("relative-disparity", "relative-depth", "metric-depth")
CALIBRATION_FORMAT = "uavid3d-calibration"
DISPARITY_POLICY = "aligned disparity <= 0 or non-finite -> 1/max_depth"


@dataclass
class Frame:
    """Everything a method may use about one frame.

    Attributes:
        camera, cam_from_world: intrinsics at the prediction/GT size, and the pose.
        agl: height above ground (metres); NaN = unknown (then taken from ``tiles`` if any).
        depth_range: (min, max) evaluation range in metres (range mask, disparity policy).
        gt_depth: (H, W) reference depth, only for the offline ``reference-*`` methods.
        tiles: the scene's GDEM :class:`~uavid3d.geo.tiles.TileStore` (TanDepth).
        frame_id, sequence, index: identity and order (temporal smoothing).
        kind: what ``rel`` is (``PRED_KINDS``).
        cache: per-frame memo shared by methods (the CSF mask is computed once per frame).
        views: the frame's scene for multi-view methods (``flow-triangulation``): an object
            with ``frames`` (records with ``frame_id``, ``sequence``, ``index``, ``camera``,
            ``cam_from_world``) and ``load_rgb(frame_id)``, e.g. a ``uavid3d.store.Scene``;
            online methods read only those two. None: single-image only.
        semantic: (H, W) uint8 UAVid class indices of the frame (``uavid3d.store.semantic``:
            0 clutter, 1 building, 2 road, 3 tree, 4 low vegetation, 5 moving car, 6 static
            car, 7 human; 255 no label), at the GT size; None when the frame has no label.
            :func:`semantic_ground` gives the paper's ground classes (road + low vegetation).
    """

    camera: Camera
    cam_from_world: np.ndarray
    agl: float = float("nan")
    depth_range: tuple[float, float] = (30.0, 150.0)
    gt_depth: np.ndarray | None = None
    tiles: object | None = None
    frame_id: str = ""
    sequence: str = ""
    index: int = 0
    kind: str = "relative-disparity"
    cache: dict = field(default_factory=dict, repr=False, compare=False)
    views: object | None = field(default=None, repr=False, compare=False)
    semantic: np.ndarray | None = field(default=None, repr=False, compare=False)


def semantic_ground(semantic: np.ndarray) -> np.ndarray:
    """(H, W) bool: the ground classes of a :attr:`Frame.semantic` map (road, low vegetation;
    the paper's Table III). Pixels without a label (255) are not ground."""
    from ..store.semantic import ground_mask

    return ground_mask(semantic)


@dataclass
class ScaleResult:
    """Output of ``Method.recover``.

    ``depth``: (H, W) float32 metric z-depth (None when ``ok`` is False); ``scale``/``shift``:
    the fitted pair (``shift`` 0 for depth-space scaling); ``n_anchors``: points the fit used;
    ``fallback``: the name of the fallback method that produced the result, None when the
    method itself did; ``ok``: False when no method could scale the frame; ``reason``: why a
    fallback was taken or the frame failed; ``method``: who produced it."""

    depth: np.ndarray | None
    scale: float
    shift: float
    n_anchors: int
    fallback: str | None = None
    ok: bool = True
    reason: str = ""
    method: str = ""
    space: str = "disparity"
    info: dict = field(default_factory=dict)

    @classmethod
    def failed(cls, method: str, reason: str) -> ScaleResult:
        return cls(None, float("nan"), float("nan"), 0, ok=False, reason=reason, method=method)


def to_disparity(rel, kind: str) -> np.ndarray:
    """The prediction as a disparity-like map (larger = nearer), float32 (what models write;
    the fits themselves run in float64); NaN where invalid."""
    if kind not in PRED_KINDS:
        raise InputError(f"prediction kind must be one of {PRED_KINDS}, got {kind!r}")
    x = np.asarray(rel, np.float32)
    if kind == "relative-disparity":
        return x if np.isfinite(x).all() else np.where(np.isfinite(x), x, np.float32(np.nan))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.isfinite(x) & (x > 0), np.float32(1) / x, np.float32(np.nan))


def frame_disparity(rel, frame: Frame) -> np.ndarray:
    """:func:`to_disparity` of ``rel``, memoised in ``frame.cache`` so that every method of a
    frame sees the same array (and the CSF mask memo, keyed by it, is shared)."""
    hit = frame.cache.get("disparity")
    if hit is not None and hit[0] is rel:
        return hit[1]
    x = to_disparity(rel, frame.kind)
    frame.cache["disparity"] = (rel, x)
    return x


def frame_valid_gt(frame: Frame):
    """The valid pixels of ``frame.gt_depth`` in its depth range
    (:func:`uavid3d.metrics.valid_gt`), memoised in ``frame.cache``: the evaluation's scorer
    and the ``reference-*`` methods select the same pixels once. ``None`` without GT."""
    from ..metrics import valid_gt

    if frame.gt_depth is None:
        return None
    hit = frame.cache.get("valid_gt")
    if hit is None or hit[0] is not frame.gt_depth:
        lo, hi = frame.depth_range
        hit = (frame.gt_depth, valid_gt(frame.gt_depth, min_depth=lo, max_depth=hi))
        frame.cache["valid_gt"] = hit
    return hit[1]


def aligned_to_depth(disp, max_depth: float) -> np.ndarray:
    """Metric depth from an aligned disparity with the protocol's policy: <= 0 or non-finite
    becomes ``1 / max_depth`` (so depth = max_depth). float32.

    A float32 disparity is inverted in float32: IEEE division rounds correctly, and rounding a
    float64 quotient to float32 gives the same correctly rounded value (53 >= 2 x 24 + 2 bits),
    so this is bit-identical to the float64 path without converting every pixel."""
    d = np.asarray(disp)
    if d.dtype != np.float32:
        d = d.astype(np.float64, copy=False)
    ok = d > 0  # False for NaN too
    out = np.full(d.shape, np.float32(max_depth), np.float32)
    with np.errstate(over="ignore"):  # 1 / a subnormal float32 is inf, as the float64 path casts it
        np.divide(d.dtype.type(1), d, out=out, where=ok, casting="unsafe")
    return out


def frame_agl(frame: Frame) -> float:
    """The frame's AGL: its own value when finite, else from the GDEM below the camera."""
    if np.isfinite(frame.agl) and frame.agl > 0:
        return float(frame.agl)
    if frame.tiles is not None:
        a = frame.tiles.agl(frame.cam_from_world)
        if np.isfinite(a) and a > 0:
            return float(a)
    return float("nan")


# -- calibration -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Calibration:
    """Fixed disparity-space scaling ``(scale, shift)`` calibrated on validation data
    (``uavid3d calibrate``), for ``fixed`` and for the rough scaling inside the adapted CSF."""

    scale: float
    shift: float
    source: str = ""
    record: dict = field(default_factory=dict, compare=False, repr=False)


def load_calibration(cal) -> Calibration:
    """A :class:`Calibration` from a path to ``calib.json``, its dict, or a Calibration."""
    if isinstance(cal, Calibration):
        return cal
    if cal is None:
        raise InputError("this method needs a calibration: run `uavid3d calibrate --data GT_DIR "
                         "--pred PRED_DIR --out calib.json` on validation data and pass "
                         "--calibration calib.json")  # fmt: skip
    src = "<dict>"
    if isinstance(cal, (str, Path)):
        src = str(cal)
        p = Path(cal)
        if not p.exists():
            raise InputError(f"{p}: calibration file not found")
        try:
            cal = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise InputError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(cal, dict) or cal.get("format") != CALIBRATION_FORMAT:
        raise InputError(f"{src}: not a {CALIBRATION_FORMAT} file")
    if cal.get("space", "disparity") != "disparity":
        raise InputError(f"{src}: calibration space {cal.get('space')!r}, expected 'disparity'")
    s, t = float(cal["scale"]), float(cal["shift"])
    if not (np.isfinite(s) and np.isfinite(t) and s > 0):
        raise InputError(f"{src}: calibration scale must be finite and > 0, got {s}, {t}")
    return Calibration(s, t, src, cal)


# -- methods and their registry ----------------------------------------------------------------
class Method:
    """Base class. Subclasses are dataclasses (their fields are the parameters) with a
    ``name`` class attribute and ``recover(rel, frame) -> ScaleResult``, and declare their
    facts as class attributes (read through :func:`method_info`):

    * ``offline``: uses the frame's reference depth (an upper bound, never ranked);
    * ``needs_tiles``: uses the scene's GDEM tiles;
    * ``needs_calibration``: takes and needs a calibration (``uavid3d calibrate``);
    * ``fallback``: the method it uses when it cannot scale a frame, or None (a method with a
      ``fallback`` parameter declares its default there)."""

    name = "?"
    offline = False
    needs_tiles = False
    needs_calibration = False
    fallback = None

    def recover(self, rel, frame: Frame) -> ScaleResult:  # pragma: no cover - interface
        raise NotImplementedError

    def params(self) -> dict:
        """Parameters for the protocol record (JSON-friendly)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Calibration):
                v = {"scale": v.scale, "shift": v.shift, "source": v.source}
            elif dataclasses.is_dataclass(v):
                v = dataclasses.asdict(v)
            elif isinstance(v, Method):
                v = {"name": v.name, **v.params()}
            out[f.name] = v
        return out

    def reset(self) -> None:
        """Forget state carried between frames (temporal methods); no-op otherwise."""


_REGISTRY: dict[str, type] = {}


def register_method(cls):
    """Class decorator: make ``cls`` available to :func:`get_method` under ``cls.name``."""
    _REGISTRY[cls.name] = cls
    return cls


def _load_all():
    # Importing the method modules registers them.
    from . import camera_height, fixed, flow, none, reference, tandepth, temporal  # noqa: F401


@dataclass(frozen=True)
class MethodInfo:
    """What the benchmark needs to know about a registered method (its class attributes)."""

    name: str
    offline: bool
    needs_tiles: bool
    needs_calibration: bool
    fallback: str | None


def list_methods(offline: bool | None = None) -> list[str]:
    """Registered method names, sorted; only the offline (True) or online (False) ones when
    ``offline`` is given."""
    _load_all()
    return sorted(n for n, c in _REGISTRY.items() if offline is None or c.offline == offline)


def method_info(name: str) -> MethodInfo:
    """The facts of method ``name`` (:class:`MethodInfo`); unknown names raise
    :class:`InputError` naming the known ones."""
    cls = _method_class(name)
    return MethodInfo(name, bool(cls.offline), bool(cls.needs_tiles),
                      bool(cls.needs_calibration), cls.fallback)  # fmt: skip


def is_offline(spec: str) -> bool:
    """Whether the method of ``spec`` (a name or ``name:key=value,...``) is a registered
    offline method; False for names the registry does not know."""
    _load_all()
    cls = _REGISTRY.get(spec.split(":", 1)[0].strip())
    return bool(cls is not None and cls.offline)


def _method_class(name: str) -> type:
    _load_all()
    if name not in _REGISTRY:
        raise InputError(f"unknown scaling method {name!r}; known: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def get_method(name: str, **params) -> Method:
    """A method instance by registry name, e.g. ``get_method("tandepth", calibration=path)``.
    Unknown names or parameters raise :class:`InputError` naming the known ones."""
    cls = _method_class(name)
    known = {f.name for f in dataclasses.fields(cls)}
    bad = set(params) - known
    if bad:
        raise InputError(f"method {name!r} has no parameter(s) {sorted(bad)}; it takes "
                         f"{sorted(known)}")  # fmt: skip
    return cls(**params)


def accepted(name: str, params: dict) -> dict:
    """The subset of ``params`` that method ``name`` takes (to build a fallback)."""
    _load_all()
    known = {f.name for f in dataclasses.fields(_REGISTRY[name])}
    return {k: v for k, v in params.items() if k in known}


def parse_method_spec(spec: str) -> tuple[str, dict]:
    """``"name"`` or ``"name:key=value,key=value"`` -> (name, params). Values are parsed as
    JSON when they can be (numbers, true/false, null), else kept as strings; a dotted key
    sets a nested parameter (``tandepth:csf.size=full,min_anchors=20``)."""
    name, _, rest = spec.partition(":")
    params: dict = {}
    for item in filter(None, rest.split(",")):
        k, eq, v = item.partition("=")
        if not eq:
            raise InputError(f"method spec {spec!r}: expected key=value, got {item!r}")
        try:
            val = json.loads(v)
        except json.JSONDecodeError:
            val = v
        *outer, last = k.strip().split(".")  # "csf.size=null" -> {"csf": {"size": None}}
        d = params
        for o in outer:
            d = d.setdefault(o, {})
        d[last] = val
    return name.strip(), params
