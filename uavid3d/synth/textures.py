"""Procedural, anti-aliased textures of the synthetic world (``docs/conventions.md``).

SIFT needs stable detail at centimetre-to-metre scales in every frame, and stable means free of
aliasing: a texture that sparkles differently from frame to frame gives features that do not
repeat. So every pattern here is filtered to the pixel footprint on the surface:

* :class:`TextureBank` holds periodic noise textures (FFT-shaped spectra, tileable by
  construction) with a mip pyramid (Fourier downsampling, so the levels stay periodic); a lookup
  picks the level from the footprint and blends two levels (trilinear). ``cv2.remap`` does the
  bilinear part; coordinates are wrapped into the tile first because remap converts its maps to
  16-bit fixed point.
* Regular patterns (road markings, roof tiles, paving joints, windows, crop rows) are box
  filtered analytically over the footprint (:func:`pulse_aa`), and per-tile random colours fade
  to their mean once a tile is smaller than a pixel.
* Metre-to-hectometre variation comes from the same bank at coarse texel sizes.
"""

from __future__ import annotations

import cv2
import numpy as np

from . import materials as M
from .rng import stream

__all__ = ["TextureBank", "pulse_aa", "hash01", "srgb_to_linear", "Albedo"]


def srgb_to_linear(c) -> np.ndarray:
    return (np.asarray(c, dtype=np.float32) / 255.0) ** 2.2


def hash01(i, j, salt: int = 0) -> np.ndarray:
    """Stable hash of integer lattice coordinates to [0, 1) (uint32 xorshift-multiply)."""
    x = (np.asarray(i, dtype=np.int64).astype(np.uint32) * np.uint32(0x8DA6B343)) ^ (
        np.asarray(j, dtype=np.int64).astype(np.uint32) * np.uint32(0xD8163841)
    )
    x ^= np.uint32(salt * 0x9E3779B1 & 0xFFFFFFFF)
    x ^= x >> np.uint32(16)
    x *= np.uint32(0x7FEB352D)
    x ^= x >> np.uint32(15)
    x *= np.uint32(0x846CA68B)
    x ^= x >> np.uint32(16)
    return (x >> np.uint32(8)).astype(np.float32) / np.float32(1 << 24)


def pulse_aa(x, period, width, fp):
    """Box-filtered periodic pulse train (1 inside ``[k*period, k*period + width)``), filtered
    over a footprint ``fp`` (same units), so thin lines fade to their coverage instead of
    aliasing."""
    fp = np.maximum(fp, 1e-4)
    P = period

    inv = 1.0 / P

    def F(t):
        q = np.floor(t * inv)
        return q * width + np.minimum(t - q * P, width)  # np.mod is slower

    return np.clip((F(x + fp / 2) - F(x - fp / 2)) / fp, 0.0, 1.0)


def fade(fp, size):
    """1 where a feature of ``size`` spans several pixels, 0 where it is sub-pixel."""
    return np.clip(1.5 - 1.0 * fp / size, 0.0, 1.0)


class TextureBank:
    """Periodic noise textures with mip pyramids.

    Kinds (each zero mean, unit std at level 0):
      0 ``pink``: 1/f^1.7 multi-scale noise (natural ground, plaster stains)
      1 ``grain``: flatter spectrum, fine granular detail (asphalt, gravel, grass blades)
      2 ``blotch``: band-pass clumps of ~8 texels (foliage, moss)
      3 ``cells``: thresholded band-pass, crisp speckles (leaves, pebbles)
    """

    N_KINDS = 4

    def __init__(self, seed: int, size: int = 1024):
        self.size = size
        rng = stream(seed, "textures")
        fy = np.fft.fftfreq(size)[:, None]
        fx = np.fft.rfftfreq(size)[None, :]
        f = np.sqrt(fx**2 + fy**2)
        f[0, 0] = 1.0
        spectra = [
            f**-1.7,
            f**-0.6 * np.exp(-((f / 0.45) ** 2)),
            np.exp(-(((f - 0.12) / 0.05) ** 2)),
            np.exp(-(((f - 0.09) / 0.04) ** 2)),
        ]
        self.levels: list[list[np.ndarray]] = []
        for k, S in enumerate(spectra):
            S = S.copy()
            S[0, 0] = 0.0
            wn = np.fft.rfft2(rng.standard_normal((size, size)))
            spec = wn * S
            base = np.fft.irfft2(spec, s=(size, size))
            std = base.std()
            mips = []
            n = size
            while n >= 8:
                # Fourier downsampling keeps every level periodic (a tileable mip chain).
                keep_y = np.r_[0 : n // 2, size - n // 2 : size]
                sub = spec[keep_y][:, : n // 2 + 1] * (n / size) ** 2
                lvl = np.fft.irfft2(sub, s=(n, n)) / std
                if k == 3:
                    lvl = np.tanh(2.0 * lvl)
                mips.append(lvl.astype(np.float32))
                n //= 2
            self.levels.append(mips)

    def sample(self, kind: int, u, v, texel_m: float, fp, angle: float = 0.0) -> np.ndarray:
        """Texture ``kind`` at surface coordinates (u, v) in metres with ``texel_m`` metres per
        level-0 texel, filtered to the footprint ``fp`` (metres). Returns float32 (N,)."""
        # float64 coordinates: texel indices reach 1e5 (km / cm), beyond float32's resolution
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        if angle:
            ca, sa = np.cos(angle), np.sin(angle)
            u, v = ca * u - sa * v, sa * u + ca * v
        mips = self.levels[kind]
        lod = np.log2(np.maximum(np.asarray(fp, dtype=np.float32) * np.float32(1.0 / texel_m), 1.0))
        lod = np.minimum(lod, np.float32(len(mips) - 1.0))
        l0 = lod.astype(np.int64)  # lod >= 0: truncation is floor
        # trilinear only in the middle of a level: near a level, that level alone (half the
        # lookups, and still continuous in the footprint)
        w = np.clip((lod - l0 - 0.25) * 2.0, 0.0, 1.0)
        blend = (w > 0) & (w < 1)
        lvl1 = np.minimum(l0 + (w >= 1), len(mips) - 1)
        out = np.empty(u.shape, np.float32)
        inv = 1.0 / texel_m
        groups = np.where(blend, -1 - l0, lvl1)  # >= 0: single level; < 0: blend from -1-g
        present = np.flatnonzero(np.bincount(groups - groups.min()))
        for g in present + groups.min():
            sel = slice(None) if len(present) == 1 else np.flatnonzero(groups == g)
            lvl = int(g) if g >= 0 else int(-1 - g)
            k = inv / 2.0**lvl
            us, vs = u[sel] * k, v[sel] * k
            a = self._lookup(mips[lvl], us, vs)
            if g < 0 and lvl + 1 < len(mips):
                b = self._lookup(mips[lvl + 1], us * 0.5, vs * 0.5)
                out[sel] = a + (b - a) * w[sel]
            else:
                out[sel] = a
        return out

    @staticmethod
    def _lookup(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        n = tex.shape[0]
        N = len(x)
        if N == 0:
            return np.zeros(0, np.float32)
        # remap maps go through 16-bit fixed point: wrap into the tile first (in float64, the
        # texel index can exceed float32's integer range); remap's own BORDER_WRAP handles the
        # bilinear neighbour across the seam. remap wants 2-D maps under 32767 per side.
        cols = 1024
        rows = -(-N // cols)
        xm = np.zeros(rows * cols, np.float32)
        ym = np.zeros(rows * cols, np.float32)
        inv = 1.0 / n
        xm[:N] = x - n * np.floor(x * inv)  # np.mod is 3x slower (sign handling)
        ym[:N] = y - n * np.floor(y * inv)
        r = cv2.remap(tex, xm.reshape(rows, cols), ym.reshape(rows, cols), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_WRAP)  # fmt: skip
        return r.ravel()[:N]


# -- palettes (sRGB) ---------------------------------------------------------------------------
PALETTE = {
    "wall": [
        (214, 208, 196),
        (206, 194, 168),
        (186, 182, 176),
        (216, 200, 164),
        (150, 82, 64),
        (196, 186, 168),
        (172, 162, 146),
        (226, 222, 214),
    ],
    "roof_tiles": [
        (128, 58, 44),
        (106, 48, 38),
        (84, 58, 50),
        (64, 64, 70),
        (146, 80, 56),
        (96, 42, 36),
        (58, 52, 50),
    ],
    "roof_flat": [(122, 122, 120), (92, 92, 94), (142, 137, 127), (105, 100, 95)],
    "canopy": [(62, 92, 36), (72, 102, 42), (52, 82, 36), (82, 106, 46), (66, 88, 30)],
    "conifer": [(38, 62, 34), (44, 70, 40), (34, 56, 30)],
    "bush": [(66, 96, 42), (76, 100, 40), (58, 86, 38)],
    "car": [
        (232, 232, 232),
        (28, 28, 30),
        (162, 164, 167),
        (118, 118, 124),
        (150, 30, 30),
        (40, 60, 122),
        (202, 202, 206),
        (60, 64, 70),
    ],
    "shed": [(140, 110, 80), (120, 95, 70), (160, 150, 140)],
}

GROUND = {
    M.ASPHALT: (78, 78, 80), M.SIDEWALK: (138, 135, 128), M.LAWN: (88, 108, 52),
    M.SOIL: (112, 86, 62), M.PAVEMENT: (150, 134, 124), M.PARKING: (98, 98, 101),
    M.FOREST_FLOOR: (72, 76, 46), M.MEADOW: (108, 122, 64), M.GRAVEL: (166, 161, 151),
    M.SAND: (182, 167, 132), M.TRACK: (142, 122, 92), M.WATER: (28, 48, 54),
    M.TRUNK: (92, 72, 52), M.CHIMNEY: (140, 72, 58), M.HVAC: (172, 172, 172),
    M.SOLAR: (30, 40, 72), M.CAR_GLASS: (24, 29, 34),
}  # fmt: skip

CROPS = [(192, 172, 112), (102, 132, 52), (122, 96, 72), (200, 190, 64), (172, 152, 102),
         (140, 150, 70)]  # fmt: skip


class Albedo:
    """Linear-RGB albedo of hit points, per material (see the module docstring)."""

    def __init__(self, bank: TextureBank, seed: int):
        self.bank = bank
        self.seed = seed
        self.ground = {k: srgb_to_linear(v) for k, v in GROUND.items()}
        self.crops = srgb_to_linear(CROPS)

    def _tex(self, kind, u, v, texel, fp, angle=0.0):
        return self.bank.sample(kind, u, v, texel, fp, angle)

    def macro(self, x, y, fp):
        """Low-frequency variation (metres to hectometres), zero mean."""
        return self._tex(0, x, y, 0.8, fp, 0.3)

    def detail(self, x, y, fp, texel=0.012, angle=0.0):
        """Fine multi-scale detail (cm to dm)."""
        return (0.55 * self._tex(1, x, y, texel, fp, angle)
                + 0.45 * self._tex(0, x, y, texel * 6.0, fp, angle + 0.7))  # fmt: skip

    # Each returns (n, 3) linear RGB for the selected points.
    def ground_cover(self, mat, x, y, fp, road, parcel):
        """Terrain points: ``mat`` (n,) ground material; ``road`` dict of per-point road frame
        (dist across, along, half width, markings flag) where on or near a road; ``parcel``
        dict of field parcel attributes."""
        n = len(mat)
        out = np.empty((n, 3), np.float32)
        mac = self.macro(x, y, fp)
        for m in np.flatnonzero(np.bincount(mat)):
            s = np.flatnonzero(mat == m)
            xs, ys, f = x[s], y[s], fp[s]
            mc = mac[s]
            if m in (M.ASPHALT, M.PARKING):
                fn = self._paved
            elif m == M.SIDEWALK or m == M.PAVEMENT:
                fn = self._paving
            elif m in (M.LAWN, M.MEADOW, M.FOREST_FLOOR):
                fn = self._grass
            elif m == M.FIELD:
                fn = self._field
            elif m == M.GCP_TARGET:
                fn = self._gcp_target
            elif m == M.TRACK:
                fn = self._track
            else:  # SOIL, GRAVEL, SAND and anything else: granular
                fn = self._granular
            out[s] = fn(m, s, xs, ys, f, mc, road, parcel)
        return np.clip(out, 0.0, 1.5)

    def _paved(self, m, s, xs, ys, f, mc, road, parcel):
        """Asphalt (tyre tracks, markings, kerbs, patches) and parking lots (bay lines)."""
        det = self._tex(1, xs, ys, 0.006, f)
        base = self.ground[m] * (1 + 0.24 * det + 0.12 * mc)[:, None]
        if m == M.ASPHALT:
            a, c, hw, mk, sw = (
                road[k][s] for k in ("along", "across", "hw", "marked", "sw")
            )
            ac = np.abs(c)
            # tyre tracks: darker, smoother bands in each lane
            lane = np.abs(ac - hw / 2)
            tyre = np.clip(1 - np.abs(lane - 0.8) / 0.35, 0, 1)
            base *= (1 - 0.10 * tyre)[:, None]
            # dashed centre line (3 m dash, 6 m gap) and solid edge lines on marked roads
            cen = pulse_aa(ac + 0.06, 1e6, 0.12, f) * pulse_aa(a, 9.0, 3.0, f)
            edge = pulse_aa(ac - (hw - 0.45), 1e6, 0.14, f)
            line = np.clip(cen + edge, 0, 1) * mk
            paint = srgb_to_linear((212, 212, 204)) * (1 + 0.08 * det[:, None])
            base = base * (1 - line[:, None]) + paint * line[:, None]
            # kerb stones where a sidewalk follows
            kerb = pulse_aa(ac - (hw - 0.16), 1e6, 0.16, f) * (sw > 0)
            base = (
                base * (1 - kerb[:, None]) + srgb_to_linear((175, 172, 165)) * kerb[:, None]
            )
            # repaired patches and cracks
            patch = np.clip((mc - 1.1) * 3, 0, 1) * 0.2
            crack = (
                (np.abs(self._tex(0, xs, ys, 0.05, f, 0.6)) < 0.05) * fade(f, 0.05) * 0.3
            )
            base *= (1 - patch - crack)[:, None]
        else:
            a, c = (road[k][s] for k in ("along", "across"))
            line = pulse_aa(xs * 0 + parcel["lot_u"][s], 2.6, 0.12, f) * (
                1 - pulse_aa(parcel["lot_v"][s], 5.6, 0.6, f))  # fmt: skip
            paint = srgb_to_linear((214, 214, 206))
            base = base * (1 - line[:, None]) + paint * line[:, None]
        return base

    def _paving(self, m, s, xs, ys, f, mc, road, parcel):
        """Sidewalk and pavement tiles with joints."""
        a, c = (road[k][s] for k in ("along", "across"))
        tile = 0.30 if m == M.SIDEWALK else 0.20
        tw = 0.30 if m == M.SIDEWALK else 0.10
        ja = pulse_aa(a, tile, 0.015, f)
        jc = pulse_aa(c + 0.5 * tile * (np.floor(a / tile) % 2), tw, 0.015, f)
        joint = np.clip(ja + jc, 0, 1)
        tv = (hash01(np.floor(a / tile), np.floor(c / tw), 11) - 0.5) * fade(f, tile)
        det = self._tex(1, xs, ys, 0.006, f)
        base = self.ground[m] * (1 + 0.14 * det + 0.22 * tv + 0.10 * mc)[:, None]
        base *= (1 - 0.35 * joint)[:, None]
        return base

    def _grass(self, m, s, xs, ys, f, mc, road, parcel):
        """Lawn, meadow and forest floor: blades, clumps, dry patches, mowing stripes."""
        # blades and clumps (cm-dm), patches (m), dry/lush areas (tens of m)
        det = self._tex(3, xs, ys, 0.02, f)
        clump = self._tex(2, xs, ys, 0.06, f, 1.9)
        dry = np.clip(0.8 * mc + 0.3 * clump, -1.5, 1.5)
        # each garden / lot its own shade of green
        lot = (
            hash01(np.floor(parcel["lot_u"][s] / 17), np.floor(parcel["lot_v"][s] / 23), 9)
            - 0.5
        ) * (m == M.LAWN)
        col = (
            self.ground[m][None, :]
            * (1 + 0.38 * det + 0.18 * clump + 0.12 * mc + 0.25 * lot)[:, None]
        )
        mix = np.clip(dry * 0.5, 0, 0.7)[:, None]
        col = (
            col * (1 - mix)
            + srgb_to_linear((138, 128, 78))[None, :] * (1 + 0.3 * det)[:, None] * mix
        )
        if m == M.LAWN:
            # faint mowing stripes on some lots
            lu, lv = parcel["lot_u"][s], parcel["lot_v"][s]
            iu, iv = np.floor(lu / 22), np.floor(lv / 28)
            ang = parcel["lot_angle"][s] + np.pi / 2 * np.round(hash01(iu, iv, 3))
            t = xs * np.cos(ang) + ys * np.sin(ang)
            on = hash01(iu, iv, 4) < 0.4
            col *= (1 + 0.05 * on * (2 * pulse_aa(t, 2.4, 1.2, f) - 1))[:, None]
        if m == M.MEADOW:
            spk = np.clip(det - 0.6, 0, 1)
            col = col + spk[:, None] * srgb_to_linear((190, 180, 120))[None, :] * 0.5
        if m == M.FOREST_FLOOR:
            col *= (0.8 + 0.3 * clump)[:, None]
        base = col
        return base

    def _field(self, m, s, xs, ys, f, mc, road, parcel):
        """Field parcels: crop rows and tramlines."""
        crop = parcel["crop"][s]
        col = self.crops[crop]
        pa = parcel["row_t"][s]
        period = parcel["row_period"][s]
        rows = 2 * pulse_aa(pa, period, 0.5 * period, f) - 1
        tram = pulse_aa(parcel["row_t"][s], 18.0, 0.35, f) + pulse_aa(
            parcel["row_t"][s] - 1.9, 18.0, 0.35, f)  # fmt: skip
        det = self._tex(1, xs, ys, 0.008, f)
        col = col * (1 + 0.22 * rows * fade(f, period) + 0.3 * det + 0.2 * mc)[:, None]
        col *= (1 - 0.3 * np.clip(tram, 0, 1))[:, None]
        base = col
        return base

    def _gcp_target(self, m, s, xs, ys, f, mc, road, parcel):
        """A GCP target: black and white quarters."""
        q = parcel["gcp_q"][s]
        det = np.zeros(len(s), np.float32)
        base = np.where(q[:, None] > 0.5, srgb_to_linear((235, 235, 230)),
                        srgb_to_linear((20, 20, 22))) * (1 + 0.05 * det)[:, None]  # fmt: skip
        return base

    def _track(self, m, s, xs, ys, f, mc, road, parcel):
        """Dirt track: ruts and a grassy middle."""
        c = road["across"][s]
        hw = road["hw"][s]
        rut = pulse_aa(np.abs(c) - 0.55, 1e6, 0.35, f)
        det = self._tex(1, xs, ys, 0.008, f)
        grassy = np.clip(1 - np.abs(c) / 0.3, 0, 1) * 0.6 + np.clip(
            (np.abs(c) - hw + 0.5) * 1.5, 0, 1)  # fmt: skip
        col = self.ground[m][None, :] * (1 + 0.3 * det + 0.12 * mc)[:, None]
        col *= (1 - 0.25 * rut)[:, None]
        g = np.clip(grassy, 0, 1)[:, None]
        base = col * (1 - g) + self.ground[M.MEADOW][None, :] * (1 + 0.3 * det)[:, None] * g
        return base

    def _granular(self, m, s, xs, ys, f, mc, road, parcel):
        """Soil, gravel, sand and anything else: granular."""
        det = self._tex(1, xs, ys, 0.007, f)
        base = self.ground.get(int(m), self.ground[M.SOIL])[None, :] * (
            1 + 0.3 * det + 0.15 * mc)[:, None]  # fmt: skip
        return base

    def water(self, x, y, fp):
        rip = self._tex(0, x, y, 0.05, fp, 0.2)
        return self.ground[M.WATER][None, :] * (1 + 0.15 * rip)[:, None], rip

    def wall(self, u, v, fp, color, param):
        """Facade: plaster, windows on a floor grid. ``param`` = (floor height, window spacing,
        window width, window height)."""
        fh, sp, ww, wh = param.T
        det = self._tex(0, u, v, 0.04, fp)
        col = color * (1 + 0.10 * det)[:, None]
        vv = v - 0.9
        ok = (vv > -0.2) & (ww > 0)
        win = pulse_aa(u - 0.6, sp, ww, fp) * pulse_aa(vv, fh, wh, fp) * ok
        frame = pulse_aa(u - 0.6 - 0.07, sp, ww + 0.14, fp) * pulse_aa(vv + 0.07, fh, wh + 0.14, fp)
        frame = np.clip(frame - win, 0, 1) * ok
        # each window its own brightness (reflections, curtains)
        k = hash01(np.floor((u - 0.6) / np.maximum(sp, 0.1)), np.floor(vv / np.maximum(fh, 0.1)), 7)
        glass = srgb_to_linear((44, 52, 62)) * (0.6 + 1.2 * k**2 + 0.15 * det)[:, None]
        col = col * (1 - win[:, None]) + glass * win[:, None]
        col = col * (1 - frame[:, None]) + srgb_to_linear((225, 225, 222)) * frame[:, None]
        # plinth and rain streaks
        col *= (1 - 0.28 * np.clip(1 - v / 0.6, 0, 1))[:, None]
        streak = np.clip(self._tex(2, u * 6.0, v * 0.4, 0.3, fp) * 0.05, -0.1, 0.1)
        col *= (1 + streak)[:, None]
        return col

    def roof_tiles(self, u, v, fp, color):
        row_h, col_w = 0.33, 0.25
        row = np.floor(v / row_h)
        fr = v / row_h - row
        fd = fade(fp, row_h)
        ramp = (0.78 + 0.3 * fr - 0.93) * fd  # overlapping rows: darker under the next row
        shift = 0.5 * col_w * (row % 2)
        gap = pulse_aa(u + shift, col_w, 0.018, fp)
        tile = (hash01(np.floor((u + shift) / col_w), row, 5) - 0.5) * fade(fp, col_w)
        det = self._tex(1, u, v, 0.01, fp)
        weather = self._tex(0, u, v, 0.1, fp, 0.4)
        moss = np.clip(weather - 0.8, 0, 2) * 0.25
        col = (
            color
            * (1 + ramp + 0.22 * tile + 0.12 * det + 0.12 * weather)[:, None]
            * (1 - 0.35 * gap)[:, None]
        )
        col = col * (1 - moss[:, None]) + srgb_to_linear((90, 95, 60)) * moss[:, None]
        return col

    def roof_flat(self, u, v, fp, color):
        det = self._tex(3, u, v, 0.02, fp)
        stain = self._tex(0, u, v, 0.25, fp, 0.5)
        return color * (1 + 0.25 * det + 0.15 * stain)[:, None]

    def solar(self, u, v, fp):
        cell = pulse_aa(u, 1.0, 0.03, fp) + pulse_aa(v, 1.65, 0.03, fp)
        det = self._tex(0, u, v, 0.05, fp)
        col = self.ground[M.SOLAR][None, :] * (1 + 0.1 * det)[:, None]
        return col * (1 + 1.5 * np.clip(cell, 0, 1))[:, None]

    def foliage(self, x, y, z, nrm, fp, color):
        """Triplanar leaf clumps for canopies, conifers and bushes."""
        w = np.abs(nrm) ** 4
        w /= w.sum(1, keepdims=True)
        t = np.zeros(len(x), np.float32)
        for k, (a, b) in enumerate(((y, z), (x, z), (x, y))):
            sel = w[:, k] > 0.02
            if np.any(sel):
                s = np.flatnonzero(sel)
                val = self._tex(3, a[s], b[s], 0.02, fp[s], 0.8 * k)
                t[s] += w[s, k] * val
        return color * np.clip(1 + 0.42 * t, 0.2, 2.0)[:, None]

    def generic(self, x, y, z, nrm, fp, color, texel=0.01, contrast=0.15):
        w = np.abs(nrm)
        k = np.argmax(w, axis=1)
        a = np.where(k == 0, y, x)
        b = np.where(k == 2, y, z)
        det = self._tex(1, a, b, texel, fp)
        return color * (1 + contrast * det)[:, None]
