"""COLMAP dense-workspace files: the binary depth/normal array format and the workspace layout.

Array format (``colmap/src/colmap/mvs/mat.h``, ``Mat<T>::Read/Write``; the same as
``scripts/python/read_write_dense.py``): an ASCII header ``"<width>&<height>&<channels>&"``
followed by little-endian float32 data stored plane by plane, each plane row-major
(element ``(row, col, c)`` at ``c * W * H + row * W + col``).  In numpy terms: the data is the
(C, H, W) C-ordered array, i.e. the (W, H, C) array in Fortran order.

Workspace layout (what ``pycolmap.undistort_images`` writes and ``stereo_fusion`` reads)::

    WS/images/<name>                     undistorted images
    WS/sparse/{cameras,images,points3D}.bin
    WS/stereo/patch-match.cfg            <name>\\n<src1>, <src2>, ...\\n   (or "__auto__, 20")
    WS/stereo/fusion.cfg                 one image name per line
    WS/stereo/depth_maps/<name>.<type>.bin    type: photometric | geometric
    WS/stereo/normal_maps/<name>.<type>.bin

Pixel convention of COLMAP's MVS (read in ``fusion.cc``: a pixel ``(row, col)`` is
back-projected at ``K^-1 (col, row, 1)``; ``patch_match_cuda.cu`` does the same): the *index* of
a pixel is its coordinate, whereas COLMAP's SfM and our conventions put pixel centres at +0.5.
:func:`mvs_camera` shifts the principal point by -0.5 for the MVS workspace, so that depth maps
hold the depth at our pixel centres and fused points land in the middle of the pixels they came
from. Without it the whole reconstruction is half a pixel off and the fused points fall on
pixel corners of the +0.5 projector: with exact depth maps of the toy scene AbsRel doubles
(0.0018 -> 0.0038) and coverage drops by 3 points (measured).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..camera import Camera, from_pycolmap, pose_from_pycolmap
from ..errors import InputError
from ..store import atomic_write, atomic_write_bytes

__all__ = [
    "read_array",
    "write_array",
    "WorkspaceModel",
    "read_workspace",
    "write_workspace",
    "mvs_camera",
    "write_configs",
    "read_patch_match_cfg",
]


def write_array(path: str | os.PathLike, arr: np.ndarray) -> None:
    """Write an (H, W) or (H, W, C) array in COLMAP's dense binary format (float32)."""
    a = np.asarray(arr, dtype=np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3:
        raise ValueError(f"array must be (H, W) or (H, W, C), got {a.shape}")
    H, W, C = a.shape
    header = f"{W}&{H}&{C}&".encode()
    data = np.ascontiguousarray(a.transpose(2, 0, 1)).astype("<f4").tobytes()
    atomic_write_bytes(path, header + data)


def read_array(path: str | os.PathLike) -> np.ndarray:
    """Read a COLMAP dense array -> (H, W) for one channel, else (H, W, C), float32."""
    path = Path(path)
    raw = path.read_bytes()
    # The header is three '&'-terminated integers.
    pos, dims = 0, []
    for _ in range(3):
        end = raw.find(b"&", pos)
        if end < 0 or end - pos > 20:
            raise InputError(f"{path}: not a COLMAP dense array (bad header)")
        try:
            dims.append(int(raw[pos:end]))
        except ValueError:
            raise InputError(f"{path}: not a COLMAP dense array (bad header)") from None
        pos = end + 1
    W, H, C = dims
    data = np.frombuffer(raw, dtype="<f4", offset=pos)
    if data.size != W * H * C:
        raise InputError(f"{path}: {data.size} values, header says {W}x{H}x{C}")
    a = data.reshape(C, H, W).transpose(1, 2, 0).astype(np.float32)
    return a[:, :, 0] if C == 1 else a


# -- the sparse model of a workspace --------------------------------------------------------------
class WorkspaceModel:
    """Cameras, poses and sparse points of an undistorted COLMAP workspace, by image name.

    Attributes:
        root: the workspace folder.
        names: image names, sorted.
        cameras: name -> :class:`Camera` (our +0.5 pixel-centre convention, as in the model).
        poses: name -> 4x4 ``cam_from_world``.
        points: (P, 3) float64 sparse points.
        observations: name -> int array of the point rows the image observes.
    """

    def __init__(self, root, names, cameras, poses, points, observations):
        self.root = Path(root)
        self.names = list(names)
        self.cameras = cameras
        self.poses = poses
        self.points = points
        self.observations = observations

    def image_path(self, name: str) -> Path:
        return self.root / "images" / name


def read_workspace(root: str | os.PathLike) -> WorkspaceModel:
    """Read ``root/sparse`` (binary or text) of an undistorted COLMAP workspace."""
    import pycolmap

    root = Path(root)
    sparse = root / "sparse"
    if not (sparse / "cameras.bin").exists() and not (sparse / "cameras.txt").exists():
        raise InputError(f"{sparse}: no COLMAP model (cameras.bin); is {root} an undistorted "
                         "COLMAP workspace (images/, sparse/, stereo/)?")  # fmt: skip
    if not (root / "images").is_dir():
        raise InputError(f"{root / 'images'}: missing; not an undistorted COLMAP workspace")
    rec = pycolmap.Reconstruction(str(sparse))
    ids = sorted(rec.points3D.keys())
    row_of = {pid: i for i, pid in enumerate(ids)}
    points = np.array([rec.points3D[p].xyz for p in ids], dtype=np.float64).reshape(-1, 3)
    cameras, poses, obs = {}, {}, {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        try:
            cameras[img.name] = from_pycolmap(rec.cameras[img.camera_id])
        except ValueError as e:
            raise InputError(f"{sparse}: image {img.name}: {e}") from None
        poses[img.name] = pose_from_pycolmap(img.cam_from_world())
        pids = [p.point3D_id for p in img.points2D if p.has_point3D()]
        obs[img.name] = np.array([row_of[p] for p in pids if p in row_of], dtype=np.int64)
    names = sorted(cameras)
    return WorkspaceModel(root, names, cameras, poses, points, obs)


def mvs_camera(camera: Camera) -> Camera:
    """The camera as COLMAP's MVS must see it: principal point shifted by -0.5 (see the module
    docstring), so that MVS pixel index ``(col, row)`` is our pixel centre ``(col+.5, row+.5)``."""
    K = camera.K.copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return Camera(K, camera.width, camera.height)


def write_workspace(
    root: str | os.PathLike,
    names: list[str],
    cameras: dict[str, Camera],
    poses: dict[str, np.ndarray],
    *,
    images: dict[str, np.ndarray] | None = None,
    image_dir: str | os.PathLike | None = None,
    points: np.ndarray | None = None,
    observations: dict[str, np.ndarray] | None = None,
    shift_principal_point: bool = False,
) -> Path:
    """Write an undistorted COLMAP workspace (``images/``, ``sparse/``, ``stereo/``).

    Args:
        names: image names (file names under ``images/``).
        cameras, poses: per name, the :class:`Camera` (+0.5 convention) and ``cam_from_world``.
        images: per name an (H, W, 3) uint8 RGB image to write; or
        image_dir: a folder holding the images already; linked (symlink) as ``images``.
        points: (P, 3) sparse points (optional; used by view selection and depth ranges).
        observations: per name, rows of ``points`` the image observes (default: the points
            in front of the camera and inside the image).
        shift_principal_point: write the cameras through :func:`mvs_camera` (for a workspace
            that only COLMAP's MVS reads).
    """
    root = Path(root)
    (root / "sparse").mkdir(parents=True, exist_ok=True)
    for sub in ("depth_maps", "normal_maps", "consistency_graphs"):
        (root / "stereo" / sub).mkdir(parents=True, exist_ok=True)
    if images is not None:
        _write_images(root / "images", names, images)
    elif image_dir is not None:
        _link_images(root / "images", Path(image_dir).resolve())
    else:
        raise ValueError("give images or image_dir")
    _sparse_model(names, cameras, poses, points, observations, shift_principal_point).write(str(root / "sparse"))
    write_configs(root, names, None)
    return root


def _write_images(img_root: Path, names: list[str], images: dict[str, np.ndarray]) -> None:
    import cv2

    img_root.mkdir(exist_ok=True)
    for n in names:
        ok, buf = cv2.imencode(Path(n).suffix or ".png", cv2.cvtColor(images[n], cv2.COLOR_RGB2BGR))
        if not ok:
            raise ValueError(f"cannot encode image {n}")
        atomic_write_bytes(img_root / n, buf.tobytes())


def _link_images(img_root: Path, src: Path) -> None:
    """``images`` as a link to ``src`` (kept when it is one already, or is ``src`` itself)."""
    if src == img_root.resolve() and not img_root.is_symlink():
        pass  # the images are in place already
    elif img_root.is_symlink() or img_root.exists():
        if img_root.is_symlink() and img_root.resolve() == src:
            pass
        elif img_root.is_symlink():
            img_root.unlink()
            img_root.symlink_to(src, target_is_directory=True)
        else:
            raise InputError(f"{img_root}: exists and is not a link to {src}")
    else:
        img_root.symlink_to(src, target_is_directory=True)


def _observed_rows(camera: Camera, pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Rows of ``pts`` in front of the camera and inside the image."""
    from ..camera import transform_points

    if not len(pts):
        return np.zeros(0, np.int64)
    pc = transform_points(pose, pts)
    front = pc[:, 2] > 1e-6
    uv = camera.project(np.where(front[:, None], pc, 1.0))
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0)
    inside &= uv[:, 1] < camera.height
    return np.flatnonzero(inside)


def _sparse_model(names, cameras, poses, points, observations, shift_principal_point: bool):
    """The pycolmap Reconstruction of the workspace: one camera per distinct intrinsics, the
    posed images with the points they observe as keypoints, the points with their tracks."""
    import pycolmap

    from ..camera import pose_to_pycolmap, to_pycolmap, transform_points

    rec = pycolmap.Reconstruction()
    cam_ids: dict[tuple, int] = {}
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=np.float64)
    tracks = [pycolmap.Track() for _ in range(len(pts))]
    for i, n in enumerate(names, start=1):
        cam = mvs_camera(cameras[n]) if shift_principal_point else cameras[n]
        key = (cam.width, cam.height, *np.round(cam.params(), 9))
        if key not in cam_ids:
            cam_ids[key] = len(cam_ids) + 1
            rec.add_camera_with_trivial_rig(to_pycolmap(cam, camera_id=cam_ids[key]))
        if observations is not None:
            rows = np.asarray(observations.get(n, []), dtype=np.int64)
        else:
            # the unshifted camera (its width and height are the shifted one's)
            rows = _observed_rows(cameras[n], poses[n], pts)
        uv = cam.project(transform_points(poses[n], pts[rows])) if len(rows) else np.zeros((0, 2))
        img = pycolmap.Image(name=n, keypoints=uv.astype(np.float64), camera_id=cam_ids[key], image_id=i)
        rec.add_image_with_trivial_frame(img, pose_to_pycolmap(poses[n]))
        for k, r in enumerate(rows):
            tracks[r].add_element(i, k)
    for p, tr in zip(pts, tracks, strict=True):
        if tr.length() >= 1:
            rec.add_point3D(p, tr, np.array([128, 128, 128], np.uint8))
    return rec


def write_configs(root, names: list[str], sources: dict[str, list[str]] | None) -> None:
    """``stereo/patch-match.cfg`` (explicit sources per image, or COLMAP's ``__auto__, 20``)
    and ``stereo/fusion.cfg`` (the images to fuse)."""
    root = Path(root)
    lines = []
    for n in names:
        lines.append(n)
        lines.append(", ".join(sources[n]) if sources else "__auto__, 20")
    with atomic_write(root / "stereo" / "patch-match.cfg", "w") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(root / "stereo" / "fusion.cfg", "w") as f:
        f.write("\n".join(names) + "\n")


def read_patch_match_cfg(path: str | os.PathLike) -> dict[str, list[str] | None]:
    """name -> explicit source names, or None for ``__auto__``."""
    path = Path(path)
    lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) % 2:
        raise InputError(f"{path}: odd number of lines (name / sources pairs expected)")
    out: dict[str, list[str] | None] = {}
    for ref, src in zip(lines[::2], lines[1::2], strict=True):
        if src.startswith("__auto__") or src.startswith("__all__"):
            out[ref] = None
        else:
            out[ref] = [s.strip() for s in src.split(",") if s.strip()]
    return out
