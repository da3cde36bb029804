"""From depth/normal maps to dense labels: maps resampled for fusion, pycolmap's
``stereo_fusion``, cloud cleaning (open3d statistical outlier removal, masks) and the per-frame
projection with the shared occlusion-aware projector (:func:`uavid3d.project.project_points`).
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..project import project_points
from ..store import atomic_write_bytes
from .colmap_io import read_array, write_array

__all__ = ["FUSION_PRESETS", "FUSION_CACHE_FRAMES", "prepare_fusion_maps", "fuse", "clean_cloud",
           "render_labels", "upsample_depth", "read_ply_points"]  # fmt: skip

log = logging.getLogger(__name__)

# COLMAP's defaults are the "geometric consistency" settings of its dense pipeline. One fused
# point consumes every consistent pixel within max_reproj_error in every view, so 2 px makes
# the cloud ~10x sparser than the pixels (measured): the label preset uses half a pixel of the
# (upsampled, see prepare_fusion_maps) fusion grid, two consistent pixels (the maps are
# consistency-checked already), and the 10 most overlapping images (25 % less time than 50,
# same cloud).
FUSION_PRESETS = {
    "colmap": {"min_num_pixels": 5, "max_reproj_error": 2.0, "max_depth_error": 0.01,
               "max_normal_error": 10.0, "max_traversal_depth": 100, "check_num_images": 50},
    "dense-labels": {"min_num_pixels": 2, "max_reproj_error": 0.5, "max_depth_error": 0.01,
                     "max_normal_error": 10.0, "max_traversal_depth": 100,
                     "check_num_images": 10},
}  # fmt: skip

# Memory of COLMAP's fusion (issue 17): without its cache it loads every frame's image, depth
# and normal map up front, 19 bytes per fusion-grid pixel (22 MB a frame at 384x768 with
# fusion_upsample 2, 40 MB at 512x1024), i.e. memory growing with the frames. Its cache (an
# LRU of ``cache_size`` GB) reads a frame's maps when the traversal reaches it: the same
# traversal, so the same cloud (measured: identical points), but one fusion thread (ours is 1
# anyway) and ~25 % more fusion time for the cache bookkeeping (55 s vs 43 s on 48 frames).
# The LRU must hold every frame one point's traversal reaches (the frames that see the point,
# linked through each frame's check_num_images overlapping ones) or it thrashes: on
# flat-urban-a (48 frames, 384x768; the longest sparse track spans 43 frames) an LRU of 24
# frames took over 5 minutes instead of 55 s, 33 frames did not slow down; on the 8-frame toy
# (every frame sees every point) 6 frames never finished. So the cache holds the larger of
# FUSION_CACHE_FRAMES frames and twice the longest sparse track, and is used only for more
# frames than that (below, the plain workspace needs the same memory and is faster).
FUSION_CACHE_FRAMES = 96
# COLMAP's CachedWorkspace counts an RGB bitmap, a float depth map and a 3-float normal map.
_FUSION_BYTES_PER_PIXEL = 3 + 4 + 12


def upsample_depth(depth: np.ndarray, factor: int, *, max_rel_spread: float = 0.02) -> np.ndarray:
    """Depth map on a ``factor``-times finer COLMAP MVS grid.

    The fusion workspace's cameras are the MVS cameras scaled by s (what COLMAP does itself
    for depth maps larger than the image), so grid pixel (c', r') is our image coordinate
    (c'/s + 0.5, r'/s + 0.5), i.e. OpenCV index (c'/s, r'/s): remap there (cv2.resize would
    be a quarter pixel off). Inverse depth is interpolated (it is linear in the pixel
    coordinates on a plane) where the 2x2 neighbourhood is valid and smooth (within
    ``max_rel_spread``), nearest otherwise, so no point is invented across an occlusion edge.
    """
    if factor == 1:
        return depth.astype(np.float32)
    H, W = depth.shape
    d = depth.astype(np.float32)
    rho = np.where(d > 0, 1.0 / np.maximum(d, 1e-6), 0).astype(np.float32)
    mx, my = np.meshgrid(np.arange(W * factor, dtype=np.float32) / factor,
                         np.arange(H * factor, dtype=np.float32) / factor)  # fmt: skip
    lin = cv2.remap(rho, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    lin = np.where(lin > 0, 1.0 / np.maximum(lin, 1e-12), 0)
    near = cv2.remap(d, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    k = np.ones((2, 2), np.uint8)
    # 2x2 min/max anchored at the top-left: the bilinear support of index (floor x, floor y).
    valid = np.where(d > 0, d, np.inf).astype(np.float32)
    dmin = cv2.erode(valid, k, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
    dmax = cv2.dilate(d, k, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
    smooth = np.isfinite(dmin) & (dmax - dmin <= max_rel_spread * dmin)
    sm = cv2.remap(smooth.astype(np.uint8), np.floor(mx), np.floor(my), cv2.INTER_NEAREST,
                   borderMode=cv2.BORDER_REPLICATE).astype(bool)  # fmt: skip
    return np.where(sm, lin, near).astype(np.float32)


def prepare_fusion_maps(mvs_root: Path, fusion_root: Path, frames: list[str], factor: int, *,
                        input_type: str = "geometric") -> Path:  # fmt: skip
    """The workspace that fusion reads: ``mvs_root`` itself for ``factor`` 1, else
    ``fusion_root``: the MVS model with cameras ``factor`` times larger, the frames' images
    resized to match (only their colour is used) and the ``input_type`` depth and normal maps
    of either back-end resampled onto that grid as ``<name>.geometric.bin``.

    Why: fusion makes at most one point per depth-map pixel, and a cloud of about one point
    per pixel, projected back with the +0.5 projector, leaves holes where the points of other
    views fall on the same pixel; 2x maps give ~4 points per label pixel, as MVS on 4K frames
    does for 512x1024 labels. Measured: exact maps of the toy scene cover 87 % (x1) / 91 % (x2)
    of the pixels; the CPU back-end on flat-urban seq1 79.5 % / 85.7 %, for 125 s / 193 s of
    stage time (AbsRel 0.0030 / 0.0037). The images must be enlarged too: pycolmap 4.2's fusion
    makes no more points than image pixels from larger depth maps (it resamples them; measured).
    Normals are carried over (nearest), not re-estimated.
    """
    from ..camera import Camera
    from .colmap_io import read_workspace, write_workspace

    if factor == 1:
        if input_type != "geometric":
            raise ValueError("fusion reads geometric maps")
        return mvs_root
    model = read_workspace(mvs_root)
    cams = {}
    for n, c in model.cameras.items():
        K = c.K.copy()
        K[:2] *= factor  # COLMAP's own scaling of the (already MVS-shifted) K
        cams[n] = Camera(K, c.width * factor, c.height * factor)
    img_dir = fusion_root / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    for n in frames:
        img = cv2.imread(str(model.image_path(n)), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"{model.image_path(n)}: not a readable image")
        big = cv2.resize(img, (cams[n].width, cams[n].height), interpolation=cv2.INTER_NEAREST)
        ok, buf = cv2.imencode(Path(n).suffix or ".png", big, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        atomic_write_bytes(img_dir / n, buf.tobytes())
    write_workspace(fusion_root, model.names, cams, model.poses, image_dir=img_dir,
                    points=model.points, observations=model.observations)  # fmt: skip
    (fusion_root / "stereo/fusion.cfg").write_text("\n".join(frames) + "\n")
    for n in frames:
        src = mvs_root / "stereo/depth_maps" / f"{n}.{input_type}.bin"
        nsrc = mvs_root / "stereo/normal_maps" / f"{n}.{input_type}.bin"
        dst = fusion_root / "stereo/depth_maps" / f"{n}.geometric.bin"
        ndst = fusion_root / "stereo/normal_maps" / f"{n}.geometric.bin"
        if not src.exists() or not nsrc.exists():
            dst.unlink(missing_ok=True)
            ndst.unlink(missing_ok=True)
            continue
        d = upsample_depth(read_array(src), factor)
        nrm = read_array(nsrc)
        H, W = d.shape
        mx, my = np.meshgrid(np.arange(W, dtype=np.float32) / factor,
                             np.arange(H, dtype=np.float32) / factor)  # fmt: skip
        nb = np.stack([cv2.remap(np.ascontiguousarray(nrm[:, :, c]), mx, my, cv2.INTER_NEAREST,
                                 borderMode=cv2.BORDER_REPLICATE) for c in range(3)], -1)  # fmt: skip
        ok = (d > 0) & (np.abs(nb).sum(axis=2) > 0)
        d[~ok] = 0
        nb[~ok] = 0
        write_array(dst, d)
        write_array(ndst, nb)
    return fusion_root


def _array_shape(path: Path) -> tuple[int, int]:
    """(W, H) from the header of a COLMAP dense array (``W&H&C&``)."""
    with open(path, "rb") as f:
        w, h = f.read(64).split(b"&")[:2]
    return int(w), int(h)


def _longest_track(mvs_root: Path, names: list[str]) -> int:
    """The most of ``names`` that observe one sparse point of the workspace's model."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(mvs_root / "sparse"))
    ids = {im.image_id for im in rec.images.values() if im.name in set(names)}
    return max((len({e.image_id for e in p.track.elements} & ids) for p in rec.points3D.values()),
               default=0)  # fmt: skip


def _fusion_cache(mvs_root: Path, options: dict, num_threads: int,
                  cache_frames: int | None = None) -> float | None:  # fmt: skip
    """The cache size in GB that fusion of ``mvs_root`` runs with, None for none: room for
    ``cache_frames`` frames of the fusion grid (default: see :data:`FUSION_CACHE_FRAMES`), only
    with one thread (the cache runs one), more frames than that, and unless ``options`` set
    ``use_cache`` themselves."""
    if "use_cache" in options or int(num_threads) != 1:
        return None
    names = [n for n in (mvs_root / "stereo/fusion.cfg").read_text().splitlines() if n.strip()]
    maps = [mvs_root / "stereo/depth_maps" / f"{n}.geometric.bin" for n in names]
    maps = [p for p in maps if p.is_file()]
    if cache_frames is None:
        if len(maps) <= FUSION_CACHE_FRAMES:
            return None
        cache_frames = max(FUSION_CACHE_FRAMES, 2 * _longest_track(mvs_root, names))
    if len(maps) <= cache_frames:
        return None
    frame_bytes = max(w * h for w, h in map(_array_shape, maps)) * _FUSION_BYTES_PER_PIXEL
    return cache_frames * frame_bytes / 2**30


def fuse(mvs_root: Path, out_ply: Path, *, options: dict, mask_dir: Path | None = None,
         num_threads: int = -1,
         cache_frames: int | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """pycolmap ``stereo_fusion`` of the workspace; returns the fused points (N, 3) float64
    and normals (N, 3) as a tuple. With one thread and more frames than a cache of
    ``cache_frames`` frames holds (default: see :data:`FUSION_CACHE_FRAMES`) the maps are read
    through COLMAP's cache instead of all loaded up front (same points)."""
    import pycolmap

    opts = pycolmap.StereoFusionOptions()
    for k, v in options.items():
        setattr(opts, k, v)
    opts.num_threads = int(num_threads)
    cache_gb = _fusion_cache(Path(mvs_root), options, num_threads, cache_frames)
    if cache_gb is not None:
        opts.use_cache, opts.cache_size = True, cache_gb
        log.info("fusion reads the maps through a %.2f GB cache", cache_gb)
    if mask_dir is not None:
        opts.mask_path = str(mask_dir)
    out_ply.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_ply.with_name(f".{out_ply.name}.tmp.ply")
    # It also builds and returns a Reconstruction of the fused points, the stage's memory peak
    # (~250 bytes a point at the end of the call, issue 17): dropped at once.
    pycolmap.stereo_fusion(str(tmp), str(mvs_root), input_type="geometric", options=opts,
                           output_type="ply")  # fmt: skip
    # COLMAP writes the points' visibility beside the cloud (~8 bytes a point): not used.
    Path(f"{tmp}.vis").unlink(missing_ok=True)
    pts, nrm = read_ply_points(tmp)
    tmp.replace(out_ply)
    return pts, nrm


_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4",
              "uint": "<u4", "float": "<f4", "double": "<f8"}  # fmt: skip


def read_ply_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Points and normals (N, 3) float64 (normals (0, 3) when absent) of a binary
    little-endian PLY with one ``vertex`` element, as COLMAP writes it; the values open3d's
    reader gives, without its three float64 copies of the cloud (points, normals, colours)."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(4096)
    end = head.find(b"end_header\n")
    lines = head[: max(end, 0)].decode("ascii", "replace").splitlines()
    if end < 0 or not lines or lines[0] != "ply" or "format binary_little_endian 1.0" not in lines:
        raise InputError(f"{path}: not a binary little-endian PLY")
    n, fields = 0, []
    for line in lines:
        w = line.split()
        if w[:2] == ["element", "vertex"]:
            n = int(w[2])
        elif w[:1] == ["element"]:
            raise InputError(f"{path}: PLY element {w[1]!r} besides the vertices")
        elif w[:1] == ["property"] and len(w) == 3 and w[1] in _PLY_TYPES:
            fields.append((w[2], _PLY_TYPES[w[1]]))
        elif w[:1] == ["property"]:
            raise InputError(f"{path}: unsupported PLY property {line!r}")
    v = np.fromfile(path, dtype=np.dtype(fields), count=n, offset=end + len(b"end_header\n"))
    if len(v) != n:
        raise InputError(f"{path}: {len(v)} vertices, header says {n}")
    names = v.dtype.names
    pts = np.stack([v[c] for c in "xyz"], 1).astype(np.float64)
    if not all(c in names for c in ("nx", "ny", "nz")):
        return pts, np.zeros((0, 3))
    return pts, np.stack([v[c] for c in ("nx", "ny", "nz")], 1).astype(np.float64)


def clean_cloud(points: np.ndarray, *, nb_neighbors: int = 20, std_ratio: float = 2.0,
                voxel: float = 0.0) -> np.ndarray:  # fmt: skip
    """Boolean keep-mask of a statistical outlier removal (open3d; the paper used
    CloudCompare's SOR): a point goes when its mean distance to its ``nb_neighbors`` nearest
    points exceeds the global mean by ``std_ratio`` standard deviations.

    With ``voxel`` > 0 the statistics run on the centroids of ``voxel``-metre cells and a
    point shares its cell's verdict: the same isolated outliers go (an isolated point is its
    own centroid), at a fraction of the cost on the ~4 points per label pixel of the fused
    cloud (SOR on 9 M points takes about a minute here).
    """
    import open3d as o3d

    P = np.asarray(points, dtype=np.float64)
    if len(P) < nb_neighbors + 1:
        return np.ones(len(P), bool)
    if voxel > 0:
        cell = np.floor((P - P.min(axis=0)) / voxel).astype(np.int64)
        # One integer key per cell (the cloud spans far fewer than 2^21 cells per axis).
        key = (cell[:, 0] << 42) | (cell[:, 1] << 21) | cell[:, 2]
        uniq, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        cent = np.zeros((len(uniq), 3))
        np.add.at(cent, inv, P)
        cent /= cnt[:, None]
        keep_cell = clean_cloud(cent, nb_neighbors=nb_neighbors, std_ratio=std_ratio)
        return keep_cell[inv]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    _, idx = pc.remove_statistical_outlier(nb_neighbors=int(nb_neighbors), std_ratio=float(std_ratio))
    keep = np.zeros(len(P), bool)
    keep[np.asarray(idx, dtype=np.int64)] = True
    return keep


def render_labels(points: np.ndarray, cameras: dict[str, Camera], poses: dict[str, np.ndarray],
                  frames: list[str], *, label_size: tuple[int, int] | None = None,
                  masks: dict[str, np.ndarray] | None = None, window=(5, 7),
                  rel_threshold: float = 0.04, max_depth: float | None = None):  # fmt: skip
    """Yield (name, depth) per frame: the cloud projected with the shared occlusion-aware
    projector, at ``label_size`` (H, W; default the image size), zero where masked."""
    P = np.ascontiguousarray(points)
    if P.dtype not in (np.float32, np.float64):
        P = P.astype(np.float64)
    for n in frames:
        cam = cameras[n]
        if label_size is not None and tuple(label_size) != cam.shape:
            cam = cam.resize(label_size[1], label_size[0])
        d = project_points(P, cam, poses[n], window=window, rel_threshold=rel_threshold)
        if masks is not None and n in masks:
            m = masks[n]
            if m.shape != d.shape:
                m = cv2.resize(m.astype(np.uint8), (d.shape[1], d.shape[0]),
                               interpolation=cv2.INTER_NEAREST).astype(bool)  # fmt: skip
            d[~m] = 0
        if max_depth is not None:
            d[d > max_depth] = 0
        yield n, d
