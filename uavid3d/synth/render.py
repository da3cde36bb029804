"""Ray-cast renderer (open3d ``RaycastingScene``, CPU): RGB with procedural texture, sun and sky
shading and cast shadows, exact z-depth, and per-pixel materials / UAVid labels.
Conventions: ``docs/conventions.md`` (OpenCV axes, pixel centres at +0.5, z-depth).

Rays go through the pixel centres with camera-frame directions ``(x, y, 1)``, so the ray
parameter of a hit *is* its z-depth. With lens distortion the directions come from undistorting
the (distorted) pixel centres (OpenCV model), so the raw frames carry real distortion while the
ground truth stays pinhole.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera
from . import materials as M
from .meshes import MAP_FRAME
from .rng import stream
from .textures import Albedo, TextureBank, srgb_to_linear

__all__ = ["Renderer", "Frame", "pixel_rays"]


@dataclass
class Frame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 z-depth, 0 = sky
    material: np.ndarray  # (H, W) uint8 material id (materials.py), 0 = sky
    normal: np.ndarray  # (H, W, 3) float32 world normals facing the camera (0 for sky)

    @property
    def labels(self) -> np.ndarray:
        """UAVid colour label image (H, W, 3) uint8."""
        return M.UAVID_COLORS[M.UAVID_OF[self.material]]


def distort_normalized(x, y, dist):
    """OpenCV's (k1, k2, p1, p2) model on normalised coordinates."""
    k1, k2, p1, p2 = (float(v) for v in dist)
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def pixel_rays(camera: Camera, distortion=None) -> np.ndarray:
    """Camera-frame ray directions with z = 1 through every pixel centre, (H*W, 3). With
    ``distortion`` (OpenCV k1, k2, p1, p2) the pixels are those of the distorted image: the
    normalised coordinates are undistorted by fixed-point iteration (to 1e-12)."""
    if distortion is None:
        return camera.rays().reshape(-1, 3)
    u, v = camera.pixel_grid()
    xd = ((u - camera.cx) / camera.fx).ravel()
    yd = ((v - camera.cy) / camera.fy).ravel()
    x, y = xd.copy(), yd.copy()
    for _ in range(100):
        ex, ey = distort_normalized(x, y, distortion)
        ex -= xd
        ey -= yd
        x -= ex
        y -= ey
        if max(np.abs(ex).max(), np.abs(ey).max()) < 1e-12:
            break
    return np.c_[x, y, np.ones(len(x))]


class Renderer:
    def __init__(self, world, epoch: str = "video"):
        self.world = world
        self.epoch = epoch
        self.mesh = world.mesh(epoch)
        self.bank = TextureBank(world.seed)
        self.albedo = Albedo(self.bank, world.seed)
        r = world.preset.render
        e, a = np.radians([r.sun_elevation_deg, r.sun_azimuth_deg])
        self.sun = np.array([np.sin(a) * np.cos(e), np.cos(a) * np.cos(e), np.sin(e)])
        self.sun_rgb = np.array([2.45, 2.35, 2.15], np.float32)
        self.sky_rgb = np.array([0.50, 0.58, 0.72], np.float32)
        self.haze_rgb = srgb_to_linear((196, 206, 216))
        self.spec = r
        self._ray_cache: dict = {}
        self._pool = None

    # -- public ------------------------------------------------------------------------------
    def render(self, camera: Camera, cam_from_world: np.ndarray, *, distortion=None,
               noise_key=None) -> Frame:  # fmt: skip
        key = (
            camera.width,
            camera.height,
            camera.K.tobytes(),
            None if distortion is None else tuple(distortion),
        )
        if key not in self._ray_cache:
            self._ray_cache = {key: pixel_rays(camera, distortion).astype(np.float32)}
        dc = self._ray_cache[key]
        T = np.asarray(cam_from_world, float)
        R = T[:3, :3]
        C = -R.T @ T[:3, 3]
        # camera -> world directions (rows), still with camera z = 1; (3,3)@(3,N) is the fast
        # BLAS layout
        dw = (R.T.astype(np.float32) @ dc.T).T
        H, W = camera.height, camera.width
        n_pix = H * W
        t, prim, bary, nflat = self.world.raycast(C, dw, self.epoch)
        miss = np.flatnonzero(prim < 0)
        if len(miss) == 0:  # the common case: no sky, no scatter needed
            depth = t.astype(np.float32)
            color, mat_img, nrm_img = self._shade_split(C, dw, t, prim, bary, nflat, camera)
        else:
            hit = np.flatnonzero(prim >= 0)
            depth = np.zeros(n_pix, np.float32)
            depth[hit] = t[hit]
            mat_img = np.zeros(n_pix, np.uint8)
            nrm_img = np.zeros((n_pix, 3), np.float32)
            color = np.zeros((n_pix, 3), np.float32)
            d = dw[miss] / np.linalg.norm(dw[miss], axis=1, keepdims=True)
            color[miss] = self._sky(d)
            if len(hit):
                color[hit], mat_img[hit], nrm_img[hit] = self._shade_split(
                    C, dw[hit], t[hit], prim[hit], bary[hit], nflat[hit], camera
                )
        rgb = self._camera_post(color.reshape(H, W, 3), camera, noise_key)
        return Frame(rgb, depth.reshape(H, W), mat_img.reshape(H, W), nrm_img.reshape(H, W, 3))

    def render_ortho(self, x0: float, y0: float, size_m: float, n_px: int) -> np.ndarray:
        """Top-down orthographic RGB (n_px x n_px, north up) of the square [x0, x0 + size_m] x
        [y0, y0 + size_m] - the map of the preview."""
        px = size_m / n_px
        u = x0 + (np.arange(n_px) + 0.5) * px
        v = y0 + size_m - (np.arange(n_px) + 0.5) * px
        X, Y = np.meshgrid(u, v)
        top = float(np.nanmax(self.world.terrain.H)) + 300.0
        o = np.c_[X.ravel(), Y.ravel(), np.full(X.size, top)]
        d = np.tile(np.array([0.0, 0.0, -1.0], np.float32), (X.size, 1))
        t, prim, bary, nflat = self.world.raycast(o, d, self.epoch)
        col = np.zeros((X.size, 3), np.float32)
        hit = np.flatnonzero(prim >= 0)
        if len(hit):
            col[hit], _, _ = self._shade(
                np.zeros(3),
                d[hit],
                t[hit],
                prim[hit],
                bary[hit],
                nflat[hit],
                None,
                origins=o[hit].astype(np.float32),
                footprint=px,
            )
        x = col / (1 + 0.35 * col * 0.92) * 0.92
        return (np.clip(x, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8).reshape(n_px, n_px, 3)

    # -- internals ---------------------------------------------------------------------------
    def _shade_split(self, C, dw, t, prim, bary, nflat, camera):
        """:meth:`_shade` on two halves of the pixels in two threads (numpy and open3d release
        the GIL; shading is per pixel, so the result is the same as in one piece)."""
        n = len(t)
        if n < 100_000:
            return self._shade(C, dw, t, prim, bary, nflat, camera)
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1)
        h = n // 2
        fut = self._pool.submit(
            self._shade, C, dw[h:], t[h:], prim[h:], bary[h:], nflat[h:], camera
        )
        a = self._shade(C, dw[:h], t[:h], prim[:h], bary[:h], nflat[:h], camera)
        b = fut.result()
        return tuple(np.concatenate([x, y]) for x, y in zip(a, b, strict=True))

    def _sky(self, d):
        up = np.clip(d[:, 2], -0.2, 1.0)[:, None]
        horizon = srgb_to_linear((200, 210, 222))
        zenith = srgb_to_linear((120, 155, 205))
        return (horizon + (zenith - horizon) * np.sqrt(np.clip(up, 0, 1))).astype(np.float32)

    def _shade(self, C, dw, t, prim, bary, nflat, camera, *, origins=None, footprint=None):
        m = self.mesh
        n = len(t)
        f32 = np.float32
        dw = dw.astype(f32)
        t32 = t.astype(f32)
        # world coordinates stay small (global shift), so float32 keeps 0.1 mm
        p = (C.astype(f32) if origins is None else origins) + dw * t32[:, None]
        mat = m.mat[prim]
        part = m.obj[prim]
        mapping = m.mapping[prim]
        nrm = self._shading_normals(prim, bary, nflat)
        dlen = np.sqrt(np.einsum("ij,ij->i", dw, dw))
        dn = dw / dlen[:, None]
        nrm *= np.where(np.einsum("ij,ij->i", nrm, dn) > 0, -1, 1).astype(f32)[:, None]
        ng = nflat.astype(f32, copy=True)
        gd = np.einsum("ij,ij->i", ng, dn)
        ng *= np.where(gd > 0, -1, 1).astype(f32)[:, None]
        cos_i = np.clip(np.abs(gd), 0.05, 1.0)
        # footprint of a pixel on the surface (metres): the distance over the focal length,
        # stretched by the incidence (partially: full stretch over-blurs oblique ground)
        if footprint is None:
            fp = (t32 * dlen * f32(1.1 / camera.fx)) / np.sqrt(cos_i)
        else:
            fp = f32(footprint) / np.sqrt(cos_i)
        alb = np.zeros((n, 3), f32)
        A = self.albedo
        ao = None
        # terrain: resolve the ground cover
        ter = np.flatnonzero(mat == M.TERRAIN)
        mat = mat.copy()
        if len(ter):
            px, py = p[ter, 0].astype(np.float64), p[ter, 1].astype(np.float64)
            gm, road, parcel = self.world.classify_ground(px, py, p[ter, 2])
            mat[ter] = gm
            alb[ter] = A.ground_cover(gm, px, py, fp[ter], road, parcel)
            ao = self.world.ground_ao(px, py)
        wat = np.flatnonzero(mat == M.WATER)
        ripple = np.zeros(n, f32)
        if len(wat):
            alb[wat], ripple[wat] = A.water(
                p[wat, 0].astype(np.float64), p[wat, 1].astype(np.float64), fp[wat]
            )
        # materials with a texture frame
        obj_mat = (mat < 20) & (mat != M.WATER) & (mat != M.TERRAIN)
        fr = np.flatnonzero(obj_mat & (mapping == MAP_FRAME))
        if len(fr):
            alb[fr] = self._frame_albedo(p[fr], prim[fr], mat[fr], part[fr], fp[fr])
        tri = np.flatnonzero(obj_mat & (mapping != MAP_FRAME))
        if len(tri):
            self._triplanar_albedo(alb, tri, p, mat, part, nrm, fp)

        # lighting: sun with cast shadows, sky ambient
        sun_dir = self.sun.astype(f32)
        ndl = nrm @ sun_dir
        li = np.flatnonzero(ndl > 0)
        sun = np.zeros(n, f32)
        if len(li):
            o = p[li] + ng[li] * f32(0.04) + sun_dir * f32(0.02)
            occ = self.world.occluded(o, np.broadcast_to(sun_dir, o.shape), epoch=self.epoch)
            sun[li] = np.where(occ, 0.0, ndl[li])
        amb = 0.55 + 0.45 * np.clip(nrm[:, 2], -1, 1)
        veg = np.isin(mat, (M.CANOPY, M.CONIFER, M.BUSH))
        amb = np.where(veg, amb * 0.8 + 0.1, amb).astype(f32)
        if ao is not None:
            k = 0.35 + 0.65 * ao
            sun[ter] *= k
            amb[ter] *= k
        col = alb * (sun[:, None] * self.sun_rgb[None, :] + amb[:, None] * self.sky_rgb[None, :])
        # specular: water and glass reflect the sky (view dependent, as in real footage)
        s = np.flatnonzero(np.isin(mat, (M.WATER, M.CAR_GLASS, M.CAR_BODY, M.SOLAR)))
        if len(s):
            col[s] = self._specular(col[s], nrm[s], dn[s], mat[s], ripple[s])
        # haze over distance
        Tr = np.exp(-(t32 * dlen) / f32(self.spec.visibility_m))[:, None]
        col = col * Tr + (self.haze_rgb * f32(0.9))[None, :] * (1 - Tr)
        return col.astype(f32), mat, nrm

    def _shading_normals(self, prim, bary, nflat):
        """Shading normals: interpolated where the mesh has vertex normals, else flat."""
        m = self.mesh
        nrm = nflat.astype(np.float32, copy=True)
        smooth = m.smooth[prim]
        sm = slice(None) if smooth.all() else np.flatnonzero(smooth)
        if smooth.any():
            vn = m.tri_vn[prim[sm]]  # (n, 3, 3)
            b = bary[sm]
            ns = (
                vn[:, 0] * (1 - b[:, 0] - b[:, 1])[:, None]
                + vn[:, 1] * b[:, 0:1]
                + vn[:, 2] * b[:, 1:2]
            )
            ns /= np.maximum(np.sqrt(np.einsum("ij,ij->i", ns, ns)), 1e-9)[:, None]
            nrm[sm] = ns
        return nrm

    def _frame_albedo(self, p, prim, mat, part, fp):
        """Albedo of hits on materials with a texture frame (walls, roofs, cars, ...)."""
        m, A = self.mesh, self.albedo
        rel = (p - m.origin[prim]).astype(np.float64)
        u = np.einsum("ij,ij->i", rel, m.tu[prim])
        v = np.einsum("ij,ij->i", rel, m.tv[prim])
        col = self.world.part_color[part]
        prm = self.world.part_param[part]
        mf, f_ = mat, fp
        out = np.empty((len(mat), 3), np.float32)
        for mm in np.flatnonzero(np.bincount(mf)):
            s = np.flatnonzero(mf == mm)
            if mm == M.WALL:
                out[s] = A.wall(u[s], v[s], f_[s], col[s], prm[s])
            elif mm == M.ROOF_TILES:
                out[s] = A.roof_tiles(u[s], v[s], f_[s], col[s])
            elif mm == M.SOLAR:
                out[s] = A.solar(u[s], v[s], f_[s])
            elif mm in (M.ROOF_FLAT, M.SHED):
                out[s] = A.roof_flat(u[s], v[s], f_[s], col[s])
            else:  # car body, glass, chimney, hvac
                out[s] = (
                    col[s] * (1 + 0.06 * self.bank.sample(1, u[s], v[s], 0.01, f_[s]))[:, None]
                )
        return out

    def _triplanar_albedo(self, alb, tri, p, mat, part, nrm, fp):
        """Albedo of the other object hits ``tri`` (foliage, trunks, hedges), into ``alb``."""
        A = self.albedo
        col = self.world.part_color[part[tri]]
        mt = mat[tri]
        fol = np.isin(mt, (M.CANOPY, M.CONIFER, M.BUSH))
        pt = p[tri].astype(np.float64)
        for sel, fn in ((np.flatnonzero(fol), "foliage"), (np.flatnonzero(~fol), "generic")):
            if len(sel) == 0:
                continue
            q = tri[sel]
            if fn == "foliage":
                alb[q] = A.foliage(pt[sel, 0], pt[sel, 1], pt[sel, 2], nrm[q], fp[q], col[sel])
            else:
                alb[q] = A.generic(
                    pt[sel, 0], pt[sel, 1], pt[sel, 2], nrm[q], fp[q], col[sel], 0.01, 0.25
                )

    def _specular(self, col, nrm, dn, mat, ripple):
        """Water and glass reflect the sky (view dependent, as in real footage)."""
        cosv = np.clip(-np.einsum("ij,ij->i", nrm, dn), 0, 1)
        fres = 0.03 + 0.97 * (1 - cosv) ** 5
        rdir = dn + 2 * cosv[:, None] * nrm
        rdir /= np.maximum(np.sqrt(np.einsum("ij,ij->i", rdir, rdir)), 1e-9)[:, None]
        sky = self._sky(rdir) * 1.3
        ms = mat
        k = np.where(ms == M.WATER, 1.0, 0.6)[:, None]
        # in place on the caller's copy: the same float32 rounding steps as before the split
        col[:] = col + sky * (fres[:, None] * k + np.where(ms == M.CAR_BODY, 0.02, 0.05)[:, None])
        col *= (1 + 0.12 * ripple)[:, None]
        return col

    def _camera_post(self, lin, camera: Camera, noise_key):
        H, W = lin.shape[:2]
        # exposure, a gentle filmic shoulder and the muted colours of compressed UAV video
        x = lin * 0.92
        x = x / (1 + 0.35 * x)
        lum = x @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        x = lum[..., None] + 0.82 * (x - lum[..., None])
        key = ("vignette", camera.width, camera.height, camera.cx, camera.cy)
        if key not in self._ray_cache:
            u, v = camera.pixel_grid()
            r2 = ((u - camera.cx) ** 2 + (v - camera.cy) ** 2) / (camera.cx**2 + camera.cy**2)
            self._ray_cache[key] = (1 - 0.18 * r2)[..., None].astype(np.float32)
        x *= self._ray_cache[key]
        srgb = np.clip(x, 0, 1) ** (1 / 2.2) * 255.0
        if self.spec.blur_px > 0:
            srgb = cv2.GaussianBlur(srgb.astype(np.float32), (0, 0), self.spec.blur_px)
        if noise_key is not None and self.spec.sensor_noise > 0:
            rng = stream(self.world.seed, "sensor", *noise_key)
            srgb += rng.standard_normal(srgb.shape, dtype=np.float32) * np.float32(
                self.spec.sensor_noise
            )
        return np.clip(np.rint(srgb), 0, 255).astype(np.uint8)
