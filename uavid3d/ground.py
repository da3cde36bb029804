"""Ground segmentation of relative depth maps: the adapted Cloth Simulation Filter of the paper
("Adapted Cloth Simulation Filter for Scale-invariant Ground Segmentation", Algorithm 1 CSF),
surface normals, and the flat-ground disparity ``h*`` of the camera-height method.

Adapted CSF, step by step (the defaults of :class:`CSFParams` are the paper's configuration,
the one ``tandepth`` and ``camera-height`` run):

1. rough metric disparity ``s_bar * rel + t_bar`` with the fixed pair calibrated on validation
   data (``uavid3d calibrate``);
2. ``cf = D*_central / median(D_bar over the central 35 rows)``; ``D*_central`` is the paper's
   ``h_agl / cos(pitch)`` (pitch from nadir there; ``h / sin(pitch)`` with our pitch below the
   horizon), computed exactly as the median flat-ground z-depth of the same rows (equal for
   zero roll at the centre row, and right for roll too);
3. the rough depth ``cf * D_bar`` is back-projected and rotated by the pose into a z-up frame
   (CSF expects z up);
4. CSF with cloth resolution 1.5 and class threshold 0.5 *on the cf-scaled cloud*, which is the
   paper's ``1.5/cf`` and ``0.5/cf`` on the unscaled one, with one difference that is on
   purpose: CSF has absolute constants inside (a 0.3 smoothing threshold for the slope
   post-processing, the cloth's start height), which only mean what they were tuned for in
   metres, so the cloud is scaled rather than the parameters; rigidness 1 (paper). CSF runs on
   the full-resolution depth map (paper, main results) and without detrending (paper).

Beyond the paper, as options (off in the defaults except the guards): CSF on a downsampled
depth map (``size``, the Discussion's speed-up, 64x128 in ``tandepth-fast``), its mask brought
back to full size (nearest); removing the terrain's trend before CSF (``detrend``, in
``tandepth-detrend``); a bounded cost (``cloth_budget`` nodes, coarsening the cloth where the
cloud's extent would need more, with few iterations of a larger time step; in both), since
CSF's cost is cloth nodes x iterations, and both grow with the view's extent and with a poor
prediction (a stretched cloud, a cloth that never settles). Always, and not in the paper: far
points (sky, horizon) and outliers that would inflate CSF's bounding box (and its cloth) are
dropped first; the C++ code's stdout is silenced at the file-descriptor level; CSF runs on one
OpenMP thread, which makes it deterministic; ``cloth_nodes.txt`` is never written.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import Camera
from .errors import UavidError

__all__ = [
    "CSFParams",
    "CSF_FAST",
    "CSF_DETREND",
    "GroundResult",
    "GroundError",
    "flat_ground_disparity",
    "run_csf",
    "csf_ground_mask",
    "normals_ground_mask",
    "up_in_camera",
    "detrend_terrain",
]


class GroundError(UavidError):
    """Ground segmentation is impossible for this frame (no ground in the central rows, too few
    valid points...); the message says why. Scaling methods turn it into a named fallback."""


def up_in_camera(cam_from_world) -> np.ndarray:
    """World +z (up) expressed in camera axes: ``R e_z``, i.e. the third column of R."""
    R = np.asarray(cam_from_world, np.float64)[:3, :3]
    return R[:, 2].copy()


def flat_ground_disparity(camera: Camera, cam_from_world, agl: float, rows: slice | None = None
                          ) -> np.ndarray:  # fmt: skip
    """``h*``: the disparity (1 / z-depth) of a horizontal ground plane ``agl`` metres below
    the camera, for every pixel centre, by exact ray/plane intersection.

    A pixel's ray with z = 1 in camera axes is ``r = K^-1 (u, v, 1)``; its height change per unit
    z-depth is ``up . r`` with ``up`` the world vertical in camera axes (it depends on pitch and
    roll only, not on heading). The ray meets the plane at z-depth ``agl / (-up . r)``, so
    ``h* = max(0, -up . r) / agl``: 0 marks rays at or above the horizon (no ground).

    Returns (H, W) float64 (only the rows ``rows`` when given)."""
    if not (np.isfinite(agl) and agl > 0):
        raise GroundError(f"AGL must be a positive height, got {agl}")
    up = up_in_camera(cam_from_world)
    u = (np.arange(camera.width) + 0.5 - camera.cx) / camera.fx
    v = (np.arange(camera.height)[rows if rows is not None else slice(None)] + 0.5
         - camera.cy) / camera.fy  # fmt: skip
    # In place: the same operations in the same order as -(a u + b v + c), one array not five.
    h = up[0] * u[None, :] + up[1] * v[:, None]
    h += up[2]
    np.maximum(np.negative(h, out=h), 0.0, out=h)
    return np.divide(h, float(agl), out=h)


@dataclass(frozen=True)
class CSFParams:
    """Parameters of the adapted CSF. The defaults are the paper's configuration where the paper
    states one: cloth resolution 1.5 and class threshold 0.5 after the cf correction (section
    "Adapted Cloth Simulation Filter"; it used 0.5 and 1.25 on the cluttered UAVid Germany),
    rigidness 1 (section "Method Parameters"), the central 35 rows for cf, CSF on the full
    resolution depth map (main results; 64x128 is the Discussion's speed-up), no detrending.
    The paper is silent on ``time_step``, ``iterations`` and ``slope_smooth``: the defaults
    are those of the official CSF Python module it used (0.65, 500, on). The guards
    (``max_range_factor`` ... ``threads``) are not in the paper (see the module docstring).

    Args:
        size: (H, W) at which CSF runs; None = the full input resolution (paper, default);
            (64, 128) in ``tandepth-fast`` (:data:`CSF_FAST`).
        slope_smooth: CSF's post-processing of steep slopes (CSF's own default: on).
        max_range_factor: drop points farther than this times the expected central distance
            (sky, horizon, far background: they add nothing to the ground mask in range and
            stretch the cloth).
        range_margin: with a known evaluation range, also drop points beyond ``range_margin``
            times its maximum (the mask is only used inside the range).
        trim_quantile: drop points outside the [q, 1-q] quantiles of each axis widened by
            ``trim_pad`` of the inter-quantile span (isolated outliers).
        max_cloth_nodes: refuse (GroundError) a cloth larger than this, instead of letting CSF
            allocate gigabytes or crash.
        threads: OpenMP threads of CSF; 1 makes it deterministic.
        detrend: remove the terrain's quadratic ("quadratic") or plane ("plane") trend before
            CSF, or not ("none", the paper, default); see :func:`detrend_terrain`.
        cloth_budget: at most this many cloth nodes: a cloud whose extent would need more
            (a shallow view, the far values of a poor prediction) gets a coarser cloth instead
            (:func:`_budget_resolution`; the resolution used is ``info["cloth_resolution"]``).
            With ``iterations`` it bounds CSF's cost (nodes x iterations) whatever the cloud;
            None (default, the paper): the cloth the cloud's extent gives.
    """

    cloth_resolution: float = 1.5
    class_threshold: float = 0.5
    rigidness: int = 1
    time_step: float = 0.65
    iterations: int = 500
    slope_smooth: bool = True
    central_rows: int = 35
    size: tuple[int, int] | None = None
    max_range_factor: float = 8.0
    range_margin: float = 2.0
    trim_quantile: float = 0.002
    trim_pad: float = 0.05
    max_cloth_nodes: int = 2_000_000
    threads: int = 1
    detrend: str = "none"
    detrend_bin_m: float = 10.0
    cloth_budget: int | None = None


# The configurations beyond the paper that have their own method names (docs/protocol.md):
# CSF at 64x128 (the paper's Discussion speed-up; ``tandepth-fast``, ``camera-height-fast``) and
# that plus a quadratic detrend (``tandepth-detrend``, ``camera-height-detrend``,
# ``tandepth-robust``). Both bound CSF's cost (protocol 1.2): at most 6144 cloth nodes and 30
# iterations, with a time step of 1.0 so that the cloth settles within them. Measured on the
# synthetic presets at 512x1024 (docs/protocol.md, "The bounded CSF of the 64x128 variants"):
# the unbounded cloth reaches 61k nodes on a shallow view with a poor prediction (up to 1.5 s
# a frame, 500 iterations without settling), the bounded one at most 6144 (``perf methods``).
_BOUNDED = {"time_step": 1.0, "iterations": 30, "cloth_budget": 6144}
CSF_FAST = CSFParams(size=(64, 128), **_BOUNDED)
CSF_DETREND = CSFParams(size=(64, 128), detrend="quadratic", **_BOUNDED)


@dataclass
class GroundResult:
    """``mask``: (H, W) bool ground at the input size. ``mask_small``: the mask at CSF's size.
    ``cf``: the correction factor; ``n_points``: points given to CSF; ``n_dropped``: points
    removed by the far/outlier guards; ``cloth_shape``: cloth nodes (x, y)."""

    mask: np.ndarray
    mask_small: np.ndarray
    cf: float
    expected_central: float
    n_points: int
    n_dropped: int
    cloth_shape: tuple[int, int]
    info: dict = field(default_factory=dict)


# -- CSF plumbing ------------------------------------------------------------------------------
@contextlib.contextmanager
def _quiet_fd1():
    """Silence C/C++ writes to stdout (CSF prints progress with std::cout) by pointing file
    descriptor 1 at /dev/null for the duration; C stdio buffers are flushed before restoring,
    so nothing leaks out later. Process-wide: other threads' stdout is muted meanwhile."""
    try:
        sys.stdout.flush()
    except (AttributeError, ValueError):
        pass
    libc = ctypes.CDLL(None)
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


_CTL = None


def _omp_limit(n: int):
    """Limit OpenMP threads for the block (threadpoolctl; the controller is built once, since
    scanning the loaded libraries costs more than a small CSF run)."""
    global _CTL
    # A declared dependency, not optional: without it CSF runs on every core and its labels
    # (and so every CSF-based score) change from run to run.
    from threadpoolctl import ThreadpoolController

    if _CTL is None:
        import CSF  # noqa: F401  (load its libgomp so the controller sees it)

        _CTL = ThreadpoolController()
    return _CTL.limit(limits=n, user_api="openmp")


def run_csf(points: np.ndarray, *, cloth_resolution: float, class_threshold: float,
            rigidness: int = 1, time_step: float = 0.65, iterations: int = 500,
            slope_smooth: bool = True, threads: int = 1) -> np.ndarray:  # fmt: skip
    """The official CSF on a z-up cloud: boolean ground flag per point. Quiet, one thread by
    default (deterministic), no ``cloth_nodes.txt``."""
    import CSF

    P = np.ascontiguousarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {P.shape}")
    csf = CSF.CSF()
    csf.params.bSloopSmooth = bool(slope_smooth)
    csf.params.cloth_resolution = float(cloth_resolution)
    csf.params.class_threshold = float(class_threshold)
    csf.params.rigidness = int(rigidness)
    csf.params.time_step = float(time_step)
    csf.params.interations = int(iterations)  # sic: CSF's spelling
    ground, off = CSF.VecInt(), CSF.VecInt()
    with _omp_limit(threads), _quiet_fd1():
        csf.setPointCloud(P)
        csf.do_filtering(ground, off, False)  # exportCloth=False: no cloth_nodes.txt
    # Converting a SWIG vector walks it in Python (~0.1 us per element): take the shorter one.
    if len(ground) <= len(off):
        flag = np.zeros(len(P), bool)
        if len(ground):
            flag[np.fromiter(ground, np.int64, len(ground))] = True
    else:
        flag = np.ones(len(P), bool)
        if len(off):
            flag[np.fromiter(off, np.int64, len(off))] = False
    return flag


# -- the adapted CSF ---------------------------------------------------------------------------
def detrend_terrain(P: np.ndarray, kind: str = "plane", *, bin_m: float = 10.0,
                    quantile: float = 0.1, iters: int = 8) -> tuple[np.ndarray, list | None]:  # fmt: skip
    """Subtract the terrain's large-scale trend from a z-up cloud before CSF.

    Why: the official CSF fails on inclined terrain -- measured here on a plain tilted plane
    of 8000 points, 1.5 m cloth, rigidness 1: a 10 % slope keeps 96-99 % of the points as
    ground, depending on its direction, a 20 % slope only 23-88 %; oblique views of hills see
    30-50 m of relief. A trend is terrain by definition, so removing it leaves CSF the job it
    is good at (objects on gently undulating ground).

    The trend: the ``quantile`` height (lower envelope, so roofs and canopies do not lift it)
    of every ``bin_m`` x ``bin_m`` cell with at least 3 points, fitted by a plane
    (``"plane"``) or a quadratic (``"quadratic"``) with Huber IRLS (``uavid3d.align`` fits
    only 1D lines, so the few lines of a 2D IRLS are written here). ``"none"`` = the paper.
    Returns the detrended copy and the coefficients (None for ``"none"``)."""
    if kind == "none" or len(P) < 50:
        return P, None
    if kind not in ("plane", "quadratic"):
        raise ValueError(f"detrend must be 'none', 'plane' or 'quadratic', got {kind!r}")
    b = np.floor(P[:, :2] / bin_m).astype(np.int64)
    b -= b.min(0)
    key = b[:, 0] * (int(b[:, 1].max()) + 1) + b[:, 1]
    order = np.lexsort((P[:, 2], key))  # by cell, then height
    ks = key[order]
    start = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    count = np.diff(np.r_[start, len(ks)])
    keep = count >= 3
    start, count = start[keep], count[keep]
    low = P[order[start + (quantile * (count - 1)).astype(np.int64)], 2]
    cell = np.searchsorted(start, np.arange(len(ks)), side="right") - 1
    inside = (cell >= 0) & (
        np.arange(len(ks)) < (start[np.maximum(cell, 0)] + count[np.maximum(cell, 0)])
    )
    sums = np.zeros((len(start), 2))
    np.add.at(sums, cell[inside], P[order[inside], :2])
    cxy = sums / count[:, None]
    if len(cxy) < (3 if kind == "plane" else 6):
        return P, None

    def design(xy):
        x, y = xy[:, 0], xy[:, 1]
        cols = [np.ones_like(x), x, y]
        if kind == "quadratic":
            cols += [x * x, x * y, y * y]
        return np.stack(cols, 1)

    A = design(cxy)
    w = np.ones(len(A))
    coef = np.zeros(A.shape[1])
    for _ in range(iters):
        sw = np.sqrt(w)
        coef = np.linalg.lstsq(A * sw[:, None], low * sw, rcond=None)[0]
        r = low - A @ coef
        sc = 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-6
        u = np.abs(r) / (1.345 * sc)
        w = np.where(u <= 1, 1.0, 1.0 / u)
    Q = P.copy()
    Q[:, 2] -= design(P[:, :2]) @ coef - coef[0]
    return Q, [float(c) for c in coef]


def _central_rows(H: int, n: int) -> slice:
    n = max(1, min(int(n), H))
    r0 = (H - n) // 2
    return slice(r0, r0 + n)


def _small_valid_disp(rel, size):
    """Downsample the relative disparity (area average) and its validity to ``size``."""
    rel = np.asarray(rel, np.float32)
    ok = np.isfinite(rel)
    every = bool(ok.all())
    H, W = rel.shape
    filled = rel if every else np.where(ok, rel, np.float32(0))
    if size is None or tuple(size) == (H, W):
        return filled, ok
    h, w = int(size[0]), int(size[1])
    r = cv2.resize(filled, (w, h), interpolation=cv2.INTER_AREA)
    if every:
        return r, np.ones((h, w), bool)
    v = cv2.resize(ok.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return r, v > 0.999


def _guarded_cloud(depth, valid, camera, cam_from_world, expected_central, params, max_depth):
    """Back-project, rotate to z up, and drop far points and outliers. Returns (points, index
    into the flattened small image, n_dropped)."""
    far = params.max_range_factor * expected_central
    if max_depth is not None:
        far = min(far, params.range_margin * float(max_depth))
    keep = valid & np.isfinite(depth) & (depth > 0) & (depth <= far)
    n0 = int(valid.sum())
    pc = camera.backproject(np.where(keep, depth, 0).astype(np.float64))
    lin = np.flatnonzero(keep.ravel())
    R = np.asarray(cam_from_world, np.float64)[:3, :3]
    P = pc @ R  # rows: R^T p (world axes, camera at the origin), z up
    if len(P) >= 20 and params.trim_quantile > 0:
        q = params.trim_quantile
        lo, hi = np.quantile(P, [q, 1 - q], axis=0)
        pad = params.trim_pad * (hi - lo) + 1e-6
        ok = np.all((P >= lo - pad) & (P <= hi + pad), axis=1)
        P, lin = P[ok], lin[ok]
    return P, lin, n0 - len(P)


def _cloth_nodes(span, res) -> float:
    """Nodes of the cloth CSF lays over a cloud of xy extent ``span`` (bounding box), an upper
    bound of CSF's own count (``floor(extent / res) + 4`` per axis)."""
    return float((np.floor(span[0] / res) + 5) * (np.floor(span[1] / res) + 5))


def _budget_resolution(span, p: CSFParams) -> float:
    """The cloth resolution: ``p.cloth_resolution``, or, where that cloth would have more nodes
    than ``cloth_budget`` (at least 36), a coarser one: times the square root of the node ratio,
    then 2 % steps until the cloth fits and no 2 % finer one does."""
    res = float(p.cloth_resolution)
    if not p.cloth_budget or _cloth_nodes(span, res) <= p.cloth_budget:
        return res
    budget = max(int(p.cloth_budget), 36)
    res *= max(1.0, float(np.sqrt(_cloth_nodes(span, res) / budget)))
    while _cloth_nodes(span, res) > budget:
        res *= 1.02
    # The node count is a step function (floor): the square-root jump can overshoot; step back.
    while res / 1.02 > p.cloth_resolution and _cloth_nodes(span, res / 1.02) <= budget:
        res /= 1.02
    return res


def csf_ground_mask(rel: np.ndarray, camera: Camera, cam_from_world, agl: float, *,
                    s_bar: float, t_bar: float, params: CSFParams | None = None,
                    max_depth: float | None = None) -> GroundResult:  # fmt: skip
    """Ground mask of a relative disparity map with the adapted CSF (module docstring).

    Args:
        rel: (H, W) relative disparity (larger = nearer) at ``camera``'s size.
        camera, cam_from_world: intrinsics and pose of the frame (OpenCV axes).
        agl: height of the camera above ground (metres).
        s_bar, t_bar: the fixed rough scaling (disparity space) from calibration.
        max_depth: the evaluation range's maximum, if known (far guard, ``range_margin``).
    Raises:
        GroundError when no central row sees the ground, the rough depth has no valid central
        pixel, the cloud is too small, or the cloth would be too large.
    """
    p = params or CSFParams()
    rel = np.asarray(rel)
    H, W = camera.height, camera.width
    if rel.shape != (H, W):
        raise ValueError(f"rel is {rel.shape}, camera is {(H, W)}")
    # Steps 1-2: cf from the central rows, at full resolution (only those rows are needed).
    rows = _central_rows(H, p.central_rows)
    hstar = flat_ground_disparity(camera, cam_from_world, agl, rows)
    if not np.any(hstar > 0):
        raise GroundError("the central rows look above the horizon: no expected ground distance")
    expected = float(np.median(1.0 / hstar[hstar > 0]))
    rough_c = s_bar * rel[rows].astype(np.float64) + t_bar
    okc = np.isfinite(rough_c) & (rough_c > 0)
    if not okc.any():
        raise GroundError("the rough scaling gives no positive disparity in the central rows")
    cf = expected / float(np.median(1.0 / rough_c[okc]))
    # Step 3: small rough-metric cloud, z up, guarded.
    small_rel, small_ok = _small_valid_disp(rel, p.size)
    h, w = small_rel.shape
    cam_s = camera if (h, w) == (H, W) else camera.resize(w, h)
    rough = s_bar * small_rel.astype(np.float64) + t_bar
    valid = small_ok & (rough > 0)
    depth = np.where(valid, cf / np.where(valid, rough, 1.0), 0.0)
    P, lin, dropped = _guarded_cloud(depth, valid, cam_s, cam_from_world, expected, p, max_depth)
    if len(P) < 10:
        raise GroundError(f"only {len(P)} valid points for CSF")
    span = P.max(0) - P.min(0)
    res = _budget_resolution(span, p)
    nodes = (int(span[0] / res) + 5, int(span[1] / res) + 5)
    if nodes[0] * nodes[1] > p.max_cloth_nodes:
        raise GroundError(f"CSF cloth of {nodes[0]}x{nodes[1]} nodes exceeds max_cloth_nodes="
                          f"{p.max_cloth_nodes} (extent {span[0]:.0f}x{span[1]:.0f} m)")  # fmt: skip
    P, trend = detrend_terrain(P, p.detrend, bin_m=p.detrend_bin_m)
    # Step 4: CSF on the cf-scaled cloud with the metric parameters.
    flag = run_csf(P, cloth_resolution=res, class_threshold=p.class_threshold,
                   rigidness=p.rigidness, time_step=p.time_step, iterations=p.iterations,
                   slope_smooth=p.slope_smooth, threads=p.threads)  # fmt: skip
    small = np.zeros(h * w, bool)
    small[lin[flag]] = True
    small = small.reshape(h, w)
    if (h, w) == (H, W):
        full = small
    else:
        full = cv2.resize(small.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
        if not small_ok.all():
            full &= np.isfinite(rel)
    return GroundResult(full, small, float(cf), expected, int(len(P)), int(dropped), nodes,
                        {"size": [h, w], "params": p.__dict__.copy(), "trend": trend,
                         "cloth_resolution": res})  # fmt: skip


def normals_ground_mask(depth: np.ndarray | None, camera: Camera, cam_from_world, *,
                        max_angle_deg: float = 25.0, size: tuple[int, int] | None = (64, 128),
                        disparity: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Pixels whose surface normal is within ``max_angle_deg`` of world up (the
    camera-height method's ground selection; paper: "normals close to ideal ground normal").

    Normals are cross products of the differences of the back-projected depth map along
    image rows and columns, rotated to world axes by the pose. They are computed at ``size``
    (area-averaged disparity; also a smoothing of the prediction's pixel noise) and brought back
    to the input size (nearest). Returns (H, W) bool; invalid depth is never ground.
    With ``size``, ``disparity`` (1 / depth, <= 0 or non-finite = invalid) may replace
    ``depth``: the same mask without the full-resolution reciprocals.
    """
    if disparity is not None and size is not None:
        disp = np.asarray(disparity, np.float32)
        ok = np.isfinite(disp) & (disp > 0)
        disp = np.where(ok, disp, np.float32(0))
        H, W = disp.shape
        d = None
        if tuple(size) == (H, W):
            d = np.where(ok, 1.0 / np.where(ok, disp, 1.0), 0.0)
    else:
        d = np.asarray(depth, np.float64)
        H, W = d.shape
        ok = np.isfinite(d) & (d > 0)
    if size is not None and tuple(size) != (H, W):
        h, w = int(size[0]), int(size[1])
        if d is not None:
            disp = np.where(ok, 1.0 / np.where(ok, d, 1.0), 0.0).astype(np.float32)
        ds = cv2.resize(disp, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
        oks = cv2.resize(ok.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.999
        ds = np.where(oks & (ds > 0), 1.0 / np.where(ds > 0, ds, 1.0), 0.0)
        cam = camera.resize(w, h)
    else:
        ds, oks, cam = d, ok, camera
    P = cam.rays() * ds[..., None]  # (h, w, 3) camera-frame points
    # Central differences inside, one-sided at the border (np.gradient).
    du = np.gradient(P, axis=1)
    dv = np.gradient(P, axis=0)
    n = np.cross(du, dv)
    up = up_in_camera(cam_from_world)
    nn = np.linalg.norm(n, axis=-1)
    cosang = np.abs(n @ up) / np.maximum(nn, 1e-300)
    good = (nn > 0) & (cosang >= np.cos(np.radians(max_angle_deg)))
    # The whole 3x3 stencil must be valid, else a difference spans a hole (border: replicated).
    okn = cv2.erode(oks.astype(np.uint8), np.ones((3, 3), np.uint8),
                    borderType=cv2.BORDER_REPLICATE) > 0  # fmt: skip
    good &= okn
    if good.shape != (H, W):
        good = cv2.resize(good.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
    return good & ok
