"""Pinhole camera and pose, in the conventions of ``docs/conventions.md``.

* OpenCV camera axes (x right, y down, z forward).
* Poses are ``cam_from_world`` 4x4 matrices (COLMAP); the camera centre is ``C = -R^T t``.
* Quaternions on disk are ``w, x, y, z``.
* Pixel centres sit at ``+0.5``: the centre of the top-left pixel is ``(0.5, 0.5)``, the same as
  COLMAP and open3d. ``K`` maps a camera point to continuous pixel coordinates; the integer
  pixel holding ``(u, v)`` is ``(floor(u), floor(v))``.
* Depth is z-depth (metres, along the optical axis), never the ray length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Camera",
    "pose_from_qt",
    "qt_from_pose",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "camera_center",
    "invert_pose",
    "transform_points",
    "look_at",
    "pose_angles",
    "to_pycolmap",
    "from_pycolmap",
    "pose_to_pycolmap",
    "pose_from_pycolmap",
]


def _check(arr, shape, name):
    """Check that ``arr`` has ``shape`` (``None`` = any); return it as float64."""
    a = np.asarray(arr, dtype=np.float64)
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape, strict=False)):
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return a


@dataclass(frozen=True)
class Camera:
    """Undistorted pinhole camera.

    Args:
        K: 3x3 intrinsic matrix (fx, fy, cx, cy; no skew), pixel centres at +0.5.
        width, height: image size in pixels.
    """

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        K = _check(self.K, (3, 3), "K").copy()
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        K.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # -- constructors -------------------------------------------------------------------------
    @classmethod
    def from_params(cls, fx, fy, cx, cy, width, height) -> Camera:
        return cls(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), width, height)

    @classmethod
    def from_fov(cls, hfov_deg: float, width: int, height: int) -> Camera:
        """Square-pixel camera with a horizontal field of view and the principal point centred."""
        fx = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
        return cls.from_params(fx, fx, width / 2, height / 2, width, height)

    # -- accessors ----------------------------------------------------------------------------
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width), numpy order."""
        return (self.height, self.width)

    def params(self) -> tuple[float, float, float, float]:
        return (self.fx, self.fy, self.cx, self.cy)

    # -- geometry -----------------------------------------------------------------------------
    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Pixel-centre coordinates ``(u, v)``, each (H, W) float64."""
        u = np.arange(self.width) + 0.5
        v = np.arange(self.height) + 0.5
        return np.meshgrid(u, v)

    def rays(self) -> np.ndarray:
        """Camera-frame ray directions with z = 1 for every pixel centre, (H, W, 3)."""
        u, v = self.pixel_grid()
        x = (u - self.cx) / self.fx
        y = (v - self.cy) / self.fy
        return np.stack([x, y, np.ones_like(x)], axis=-1)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) -> continuous pixel coordinates (N, 2). z must be > 0."""
        p = _check(points_cam, (None, 3), "points_cam")
        z = p[:, 2]
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)

    def backproject(self, depth: np.ndarray, *, mask: np.ndarray | None = None) -> np.ndarray:
        """z-depth map (H, W) -> camera-frame points (N, 3) of the valid pixels (depth > 0,
        finite, and ``mask`` where given), in row-major pixel order."""
        d = _check(depth, (self.height, self.width), "depth")
        valid = np.isfinite(d) & (d > 0)
        if mask is not None:
            valid &= _check(mask, (self.height, self.width), "mask").astype(bool)
        rays = self.rays()[valid]
        return rays * d[valid][:, None]

    def backproject_world(
        self, depth: np.ndarray, cam_from_world: np.ndarray, *, mask: np.ndarray | None = None
    ) -> np.ndarray:
        """z-depth map -> world points (N, 3) of the valid pixels."""
        pc = self.backproject(depth, mask=mask)
        return transform_points(invert_pose(cam_from_world), pc)

    # -- image operations that keep K right ---------------------------------------------------
    def resize(self, width: int, height: int) -> Camera:
        """Camera of the same view resampled to ``width x height`` (pixel-centre convention:
        u' = u * sx exactly, so cx scales with the image)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 2] *= sx
        K[1, 1] *= sy
        K[1, 2] *= sy
        return Camera(K, width, height)

    def crop(self, x0: int, y0: int, width: int, height: int) -> Camera:
        """Camera of the sub-image starting at pixel (x0, y0) with the given size."""
        if x0 < 0 or y0 < 0 or x0 + width > self.width or y0 + height > self.height:
            raise ValueError(
                f"crop ({x0}, {y0}, {width}x{height}) leaves the {self.width}x{self.height} image"
            )
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        return Camera(K, width, height)

    def scaled_to(self, height: int, width: int) -> Camera:
        """Alias of :meth:`resize` taking numpy order (H, W)."""
        return self.resize(width, height)


# -- rotations and poses ----------------------------------------------------------------------
def quat_to_rotmat(q) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` -> 3x3 rotation matrix (normalised on entry)."""
    w, x, y, z = _check(q, (4,), "quaternion") / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(R) -> np.ndarray:
    """3x3 rotation -> quaternion ``(w, x, y, z)`` with w >= 0 (Shepperd's method)."""
    R = _check(R, (3, 3), "R")
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def pose_from_qt(q, t) -> np.ndarray:
    """``cam_from_world`` 4x4 from quaternion (w, x, y, z) and translation."""
    T = np.eye(4)
    T[:3, :3] = quat_to_rotmat(q)
    T[:3, 3] = _check(t, (3,), "t")
    return T


def qt_from_pose(cam_from_world) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pose_from_qt`."""
    T = _check(cam_from_world, (4, 4), "cam_from_world")
    return rotmat_to_quat(T[:3, :3]), T[:3, 3].copy()


def invert_pose(T) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    T = _check(T, (4, 4), "pose")
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def camera_center(cam_from_world) -> np.ndarray:
    """World position of the camera centre, ``C = -R^T t``."""
    T = _check(cam_from_world, (4, 4), "cam_from_world")
    return -T[:3, :3].T @ T[:3, 3]


def transform_points(T, points) -> np.ndarray:
    """Apply a 4x4 (or 3x4) transform to (N, 3) points."""
    T = np.asarray(T, dtype=np.float64)
    p = _check(points, (None, 3), "points")
    return p @ T[:3, :3].T + T[:3, 3]


def look_at(center, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``cam_from_world`` of a camera at ``center`` looking at ``target`` in a z-up world, with
    image-up towards world ``up`` (OpenCV axes: y down in the image)."""
    c = _check(center, (3,), "center")
    f = _check(target, (3,), "target") - c
    f /= np.linalg.norm(f)
    up = _check(up, (3,), "up")
    x = np.cross(f, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along `up`: pick any image x-axis
        x = np.cross(f, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    R = np.stack([x, y, f])  # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ c
    return T


def pose_angles(cam_from_world) -> dict[str, float]:
    """Pitch, roll and heading (degrees) of a camera relative to a z-up world.

    * ``pitch``: angle of the optical axis below the horizon (0 = horizontal, 90 = nadir).
    * ``roll``: rotation of the image x-axis out of the horizontal plane (positive = right side
      down).
    * ``heading``: azimuth of the optical axis, degrees clockwise from world +y (north for a
      UTM-like world) in [0, 360).
    """
    R = _check(cam_from_world, (4, 4), "cam_from_world")[:3, :3]
    fwd = R[2]  # optical axis in world coordinates
    xax = R[0]  # image x-axis in world coordinates
    pitch = np.degrees(np.arcsin(np.clip(-fwd[2], -1, 1)))
    heading = np.degrees(np.arctan2(fwd[0], fwd[1])) % 360.0
    # Roll: angle of the image x-axis below the horizontal plane, measured in the image plane.
    roll = np.degrees(np.arcsin(np.clip(-xax[2] / max(np.cos(np.radians(pitch)), 1e-12), -1, 1)))
    return {"pitch": float(pitch), "roll": float(roll), "heading": float(heading)}


# -- pycolmap interop ------------------------------------------------------------------------
def to_pycolmap(camera: Camera, camera_id: int = 1):
    """A ``pycolmap.Camera`` (PINHOLE model) with the same intrinsics."""
    import pycolmap

    return pycolmap.Camera(
        model="PINHOLE",
        width=camera.width,
        height=camera.height,
        params=[camera.fx, camera.fy, camera.cx, camera.cy],
        camera_id=camera_id,
    )


def from_pycolmap(cam) -> Camera:
    """A :class:`Camera` from an undistorted ``pycolmap.Camera`` (PINHOLE or SIMPLE_PINHOLE)."""
    model = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
    p = list(cam.params)
    if model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif model == "PINHOLE":
        fx, fy, cx, cy = p[:4]
    else:
        raise ValueError(f"camera model {model} is not undistorted; run undistortion first")
    return Camera.from_params(fx, fy, cx, cy, cam.width, cam.height)


def pose_to_pycolmap(cam_from_world):
    """``pycolmap.Rigid3d`` from a 4x4 ``cam_from_world``."""
    import pycolmap

    T = _check(cam_from_world, (4, 4), "cam_from_world")
    return pycolmap.Rigid3d(T[:3, :4])


def pose_from_pycolmap(rigid) -> np.ndarray:
    """4x4 ``cam_from_world`` from a ``pycolmap.Rigid3d``."""
    T = np.eye(4)
    T[:3, :4] = np.asarray(rigid.matrix())
    return T
