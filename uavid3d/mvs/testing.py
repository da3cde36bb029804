"""A small textured city for the MVS tests: ground (flat or hilly) with box buildings, rendered
by ray casting (open3d) with exact z-depth, poses and K, a class-6 roof LiDAR scan, and an
undistorted COLMAP workspace built from the ground-truth poses.

It exists so that the dense stage can be tested without the full synthetic world
(``uavid3d.synth``); the stage itself never imports it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera, look_at

__all__ = ["ToyScene", "make_scene", "render", "write_las"]


def _value_noise(a, b, period, table):
    """Smooth lattice noise in [0, 1] at coordinates (a, b) metres with the given period."""
    n = table.shape[0]
    x, y = a / period, b / period
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    i0 = x0.astype(np.int64) % n
    j0 = y0.astype(np.int64) % n
    i1, j1 = (i0 + 1) % n, (j0 + 1) % n
    v00, v10, v01, v11 = table[i0, j0], table[i1, j0], table[i0, j1], table[i1, j1]
    return (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy


@dataclass
class ToyScene:
    """Geometry of the toy world (metres, z up) and its cameras."""

    vertices: np.ndarray
    triangles: np.ndarray
    tri_kind: np.ndarray  # 0 ground, 1 wall, 2 roof
    boxes: list  # (x0, y0, x1, y1, z_base, z_top)
    camera: Camera
    poses: list  # cam_from_world per frame
    ground_fn: object = field(repr=False, default=None)
    tables: np.ndarray = field(repr=False, default=None)


def make_scene(kind: str = "flat", *, n_frames: int = 12, size=(128, 256), seed: int = 0,
               altitude: float = 60.0, pitch_deg: float = 40.0, step: float = 3.0,
               hfov_deg: float = 70.0) -> ToyScene:  # fmt: skip
    """A seeded toy city. ``kind``: ``flat`` or ``hilly`` ground. The camera flies along +y at
    ``altitude`` above the terrain at the start, pitched down by ``pitch_deg``, ``step`` metres
    per frame, with a little heading and height jitter (forward-moving oblique video)."""
    rng = np.random.default_rng(seed)
    H, W = size
    if kind == "flat":
        def ground(x, y):
            return 0.3 * np.sin(x / 40.0) * np.cos(y / 55.0)
    elif kind == "hilly":
        def ground(x, y):
            return 12.0 * np.sin(x / 90.0 + 0.5) * np.cos(y / 120.0) + 6.0 * np.sin(y / 45.0)
    else:
        raise ValueError(f"kind must be flat or hilly, got {kind!r}")
    # Ground grid over the flown area.
    xs = np.arange(-200.0, 200.0 + 1e-9, 4.0)
    ys = np.arange(-120.0, 420.0 + 1e-9, 4.0)
    gx, gy = np.meshgrid(xs, ys)
    gz = ground(gx, gy)
    verts = [np.c_[gx.ravel(), gy.ravel(), gz.ravel()]]
    nx = len(xs)
    i = np.arange(len(ys) - 1)[:, None] * nx + np.arange(nx - 1)[None, :]
    i = i.ravel()
    tris = [np.r_[np.c_[i, i + 1, i + nx], np.c_[i + 1, i + nx + 1, i + nx]]]
    kinds = [np.zeros(len(tris[0]), np.int8)]
    nv = len(verts[0])
    boxes = []
    # Buildings on a jittered grid, away from nothing in particular.
    for bx in np.arange(-150.0, 151.0, 45.0):
        for by in np.arange(-60.0, 400.0, 45.0):
            if rng.random() < 0.3:
                continue
            w, d = rng.uniform(12, 28, 2)
            cx, cy = bx + rng.uniform(-8, 8), by + rng.uniform(-8, 8)
            x0, x1, y0, y1 = cx - w / 2, cx + w / 2, cy - d / 2, cy + d / 2
            zb = float(ground(np.array([x0, x1, x0, x1]), np.array([y0, y0, y1, y1])).min()) - 1
            zt = float(ground(np.array(cx), np.array(cy))) + rng.uniform(6, 22)
            boxes.append((x0, y0, x1, y1, zb, zt))
            v = np.array([[x0, y0, zb], [x1, y0, zb], [x1, y1, zb], [x0, y1, zb],
                          [x0, y0, zt], [x1, y0, zt], [x1, y1, zt], [x0, y1, zt]])  # fmt: skip
            f = np.array([[0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6],
                          [3, 0, 4], [3, 4, 7], [4, 5, 6], [4, 6, 7]])  # fmt: skip
            verts.append(v)
            tris.append(f + nv)
            kinds.append(np.array([1] * 8 + [2] * 2, np.int8))
            nv += 8
    cam = Camera.from_fov(hfov_deg, W, H)
    poses = []
    z0 = float(ground(np.array(0.0), np.array(0.0)))
    pitch = np.radians(pitch_deg)
    for k in range(n_frames):
        c = np.array([rng.normal(0, 0.5), k * step, z0 + altitude + rng.normal(0, 0.3)])
        yaw = rng.normal(0, np.radians(1.5))
        fwd = np.array([np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), -np.sin(pitch)])
        poses.append(look_at(c, c + fwd))
    tables = rng.random((4, 512, 512))
    return ToyScene(np.concatenate(verts), np.concatenate(tris).astype(np.int32),
                    np.concatenate(kinds), boxes, cam, poses, ground, tables)  # fmt: skip


def _texture(scene: ToyScene, p, kind, normal):
    """Procedural RGB (0..1) at world points: multi-octave noise on the dominant plane."""
    t = scene.tables
    ax = np.abs(normal).argmax(axis=1)
    a = np.where(ax == 0, p[:, 1], p[:, 0])
    b = np.where(ax == 2, p[:, 1], p[:, 2])
    v = (0.45 * _value_noise(a, b, 0.6, t[0]) + 0.3 * _value_noise(a, b, 2.1, t[1])
         + 0.25 * _value_noise(a, b, 7.3, t[2]))  # fmt: skip
    tint = np.array([[0.55, 0.65, 0.4], [0.8, 0.75, 0.7], [0.7, 0.35, 0.3]])[kind]
    hue = _value_noise(a + 37.0, b - 11.0, 23.0, t[3])[:, None]
    rgb = v[:, None] * (0.6 * tint + 0.4 * hue) + 0.15
    return np.clip(rgb, 0, 1)


def render(scene: ToyScene, pose: np.ndarray, *, supersample: int = 2):
    """RGB (H, W, 3) uint8 and z-depth (H, W) float32 (0 = sky) of one frame."""
    import cv2
    import open3d as o3d

    cam = scene.camera
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(scene.vertices.astype(np.float32)),
                     o3d.core.Tensor(scene.triangles.astype(np.uint32)))  # fmt: skip
    R, t = pose[:3, :3], pose[:3, 3]
    C = -R.T @ t

    def cast(camera, sub):
        rays_c = camera.rays().reshape(-1, 3)
        d = rays_c @ R  # world directions with camera z = 1, so t_hit is the z-depth
        rays = np.c_[np.broadcast_to(C, d.shape), d].astype(np.float32)
        ans = rs.cast_rays(o3d.core.Tensor(rays))
        th = ans["t_hit"].numpy().astype(np.float64)
        pid = ans["primitive_ids"].numpy()
        hit = np.isfinite(th)
        rgb = np.zeros((len(th), 3))
        if hit.any():
            p = C + d[hit] * th[hit, None]
            nrm = ans["primitive_normals"].numpy()[hit]
            rgb[hit] = _texture(scene, p, scene.tri_kind[pid[hit]], nrm)
        rgb[~hit] = [0.62, 0.75, 0.9]
        return rgb.reshape(camera.height, camera.width, 3), np.where(hit, th, 0.0)

    big = cam.resize(cam.width * supersample, cam.height * supersample)
    rgb_big, _ = cast(big, supersample)
    rgb = cv2.resize(rgb_big, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    _, depth = cast(cam, 1)
    return (np.clip(rgb * 255 + 0.5, 0, 255)).astype(np.uint8), depth.reshape(cam.shape).astype(np.float32)


def roof_points(scene: ToyScene, spacing: float = 0.5, noise: float = 0.03, seed: int = 0):
    """LiDAR-like roof samples (class 6) with Gaussian noise, (N, 3)."""
    rng = np.random.default_rng(seed)
    out = []
    for x0, y0, x1, y1, _, zt in scene.boxes:
        xs = np.arange(x0 + spacing / 2, x1, spacing)
        ys = np.arange(y0 + spacing / 2, y1, spacing)
        gx, gy = np.meshgrid(xs, ys)
        out.append(np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, zt)])
    p = np.concatenate(out)
    return p + rng.normal(0, noise, p.shape)


def write_las(path, points: np.ndarray, classification: np.ndarray) -> Path:
    """A LAS 1.4 file with scaled integer coordinates (1 mm) and classes."""
    import laspy

    hdr = laspy.LasHeader(point_format=6, version="1.4")
    hdr.scales = np.array([0.001, 0.001, 0.001])
    hdr.offsets = np.floor(points.min(axis=0))
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.classification = classification.astype(np.uint8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    las.write(str(path))
    return path


def _sample_points(depth, camera, cam_from_world, n, rng) -> np.ndarray:
    """World points of ``n`` random pixels with depth (a stand-in for SfM points)."""
    from ..camera import invert_pose, transform_points

    v, u = np.nonzero(depth > 0)
    sel = rng.choice(len(v), size=min(n, len(v)), replace=False)
    z = depth[v[sel], u[sel]].astype(np.float64)
    uc, vc = u[sel] + 0.5, v[sel] + 0.5
    pc = np.c_[(uc - camera.cx) / camera.fx * z, (vc - camera.cy) / camera.fy * z, z]
    return transform_points(invert_pose(cam_from_world), pc)


def build(out, kind="flat", *, n_frames=12, size=(128, 256), seed=0, **kw):
    """Render a toy scene into ``out``: ``workspace/`` (undistorted COLMAP workspace from the
    ground-truth poses with sparse points sampled from the GT depth), ``gt/<name>.npy`` depth,
    ``lidar.las`` (roofs class 6, ground class 2). Returns (scene, names, gt dict)."""
    from .colmap_io import write_workspace

    out = Path(out)
    scene = make_scene(kind, n_frames=n_frames, size=size, seed=seed, **kw)
    rng = np.random.default_rng(seed + 1)
    names = [f"frame_{k:04d}.png" for k in range(n_frames)]
    images, gt, pts = {}, {}, []
    (out / "gt").mkdir(parents=True, exist_ok=True)
    for n, T in zip(names, scene.poses, strict=True):
        rgb, depth = render(scene, T)
        images[n], gt[n] = rgb, depth
        np.save(out / "gt" / (Path(n).stem + ".npy"), depth)
        # Sparse points like SfM: a few hundred pixels with their true 3D point.
        pts.append(_sample_points(depth, scene.camera, T, 300, rng))
    cams = {n: scene.camera for n in names}
    poses = dict(zip(names, scene.poses, strict=True))
    write_workspace(out / "workspace", names, cams, poses, images=images,
                    points=np.concatenate(pts))  # fmt: skip
    roofs = roof_points(scene, seed=seed)
    g = rng.uniform([-150, -50], [150, 350], (20000, 2))
    ground = np.c_[g, scene.ground_fn(g[:, 0], g[:, 1])]
    write_las(out / "lidar.las", np.r_[roofs, ground],
              np.r_[np.full(len(roofs), 6), np.full(len(ground), 2)])  # fmt: skip
    return scene, names, gt


def workspace_from_scene(scene, out, *, frames: list[str] | None = None, points_per_frame: int = 400,
                         seed: int = 0) -> tuple[Path, dict[str, str]]:  # fmt: skip
    """An undistorted COLMAP workspace from a ground-truth scene of the canonical store
    (``uavid3d.store.read_scene``): its RGB frames, exact K and poses, and sparse points sampled
    from the GT depth (a stand-in for SfM points). Returns (workspace, image name -> frame id)."""
    from .colmap_io import write_workspace

    rng = np.random.default_rng(seed)
    out = Path(out)
    keep = None if frames is None else set(frames)
    recs = [r for r in scene.frames if keep is None or r.frame_id in keep]
    names = {f"{r.frame_id}.png": r.frame_id for r in recs}
    (out / "images").mkdir(parents=True, exist_ok=True)
    cams, poses, pts = {}, {}, []
    for r in recs:
        n = f"{r.frame_id}.png"
        src = scene.rgb_path(r.frame_id)
        dst = out / "images" / n
        if not dst.exists():
            dst.write_bytes(src.read_bytes())
        cams[n], poses[n] = r.camera, r.cam_from_world
        pts.append(_sample_points(scene.load_depth(r.frame_id), r.camera, r.cam_from_world,
                                  points_per_frame, rng))  # fmt: skip
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    write_workspace(out, list(names), cams, poses, image_dir=out / "images", points=P)
    return out, names
