"""Triangle-mesh primitives of the synthetic world and the accumulator that joins them into one
mesh per epoch with per-triangle attributes (material, object id, texture frame).

Texture frames: every triangle carries an ``origin`` and two in-plane unit axes ``tu``, ``tv``;
a hit point ``p`` gets texture coordinates ``((p - origin) . tu, (p - origin) . tv)`` in metres
(walls: along the wall and height above the base; roofs: along the ridge and up the slope).
Materials that are not ``MAP_FRAME`` are mapped in world xy (terrain, water) or triplanar
(vegetation), see :mod:`uavid3d.synth.textures`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["MeshAccumulator", "MeshArrays", "unit_icosphere"]

MAP_XY, MAP_FRAME, MAP_TRIPLANAR = 0, 1, 2


@dataclass
class MeshArrays:
    """One joined mesh. Per vertex: ``V`` (float64), ``VN`` (smooth normals; zeros where the
    triangle is flat-shaded). Per triangle: ``F``, ``mat``, ``obj``, ``mapping``, ``smooth``,
    ``origin``, ``tu``, ``tv``."""

    V: np.ndarray
    F: np.ndarray
    VN: np.ndarray
    mat: np.ndarray
    obj: np.ndarray
    mapping: np.ndarray
    smooth: np.ndarray
    origin: np.ndarray
    tu: np.ndarray
    tv: np.ndarray

    @property
    def n_triangles(self) -> int:
        return len(self.F)

    @property
    def tri_vn(self) -> np.ndarray:
        """(T, 3, 3) float32 vertex normals per triangle corner (one contiguous gather per hit
        instead of three scattered ones)."""
        if getattr(self, "_tri_vn", None) is None:
            self._tri_vn = np.ascontiguousarray(self.VN[self.F])
        return self._tri_vn


@dataclass
class _Part:
    V: np.ndarray
    F: np.ndarray
    mat: np.ndarray
    obj: int
    mapping: int
    origin: np.ndarray | None
    tu: np.ndarray | None
    tv: np.ndarray | None
    VN: np.ndarray | None
    epochs: frozenset


@dataclass
class MeshAccumulator:
    parts: list[_Part] = field(default_factory=list)

    def add(self, V, F, mat, *, obj=-1, mapping=MAP_XY, origin=None, tu=None, tv=None,
            VN=None, epochs=("video", "lidar")):  # fmt: skip
        V = np.asarray(V, dtype=np.float64)
        F = np.asarray(F, dtype=np.int64)
        mat = np.broadcast_to(np.asarray(mat, dtype=np.uint8), (len(F),)).copy()
        self.parts.append(_Part(V, F, mat, int(obj), int(mapping), origin, tu, tv, VN,
                                frozenset(epochs)))  # fmt: skip

    def build(self, epoch: str, exclude_mats=()) -> MeshArrays:
        Vs, Fs, VNs, mats, objs, maps, smooth, ors, tus, tvs = ([] for _ in range(10))
        off = 0
        excl = np.asarray(sorted(exclude_mats), dtype=np.uint8)
        for p in self.parts:
            if epoch not in p.epochs:
                continue
            keep = ~np.isin(p.mat, excl) if len(excl) else slice(None)
            F = p.F[keep]
            if len(F) == 0:
                continue
            n = len(F)
            Vs.append(p.V)
            Fs.append(F + off)
            off += len(p.V)
            VNs.append(p.VN if p.VN is not None else np.zeros_like(p.V))
            smooth.append(np.full(n, p.VN is not None))
            mats.append(p.mat[keep])
            objs.append(np.full(n, p.obj, np.int32))
            maps.append(np.full(n, p.mapping, np.uint8))
            if p.origin is not None:
                ors.append(np.broadcast_to(p.origin, (len(p.F), 3))[keep])
                tus.append(np.broadcast_to(p.tu, (len(p.F), 3))[keep])
                tvs.append(np.broadcast_to(p.tv, (len(p.F), 3))[keep])
            else:
                z = np.zeros((n, 3))
                ors.append(z)
                tus.append(z)
                tvs.append(z)
        return MeshArrays(
            V=np.concatenate(Vs), F=np.concatenate(Fs).astype(np.int64),
            VN=np.concatenate(VNs).astype(np.float32), mat=np.concatenate(mats),
            obj=np.concatenate(objs), mapping=np.concatenate(maps),
            smooth=np.concatenate(smooth), origin=np.concatenate(ors).astype(np.float32),
            tu=np.concatenate(tus).astype(np.float32), tv=np.concatenate(tvs).astype(np.float32),
        )  # fmt: skip


# -- primitives --------------------------------------------------------------------------------
def _frame(n):
    return np.zeros((n, 3))


def quads(corners: np.ndarray):
    """(Q, 4, 3) corners (counter-clockwise seen from outside) -> V (4Q, 3), F (2Q, 3)."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 3)
    Q = len(c)
    V = c.reshape(-1, 3)
    base = 4 * np.arange(Q)[:, None]
    F = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=0)
    order = np.argsort(np.r_[np.arange(Q), np.arange(Q)], kind="stable")
    return V, F[order]


def frames_for_quads(corners: np.ndarray, up_axis_z: bool = True):
    """Texture frame per triangle of :func:`quads`: origin = first corner, tu along the first
    edge, tv the in-plane perpendicular (pointing up / away from the first edge)."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 3)
    o = c[:, 0]
    tu = c[:, 1] - c[:, 0]
    tu /= np.linalg.norm(tu, axis=1, keepdims=True)
    e = c[:, 3] - c[:, 0]
    tv = e - (e * tu).sum(1, keepdims=True) * tu
    tv /= np.linalg.norm(tv, axis=1, keepdims=True)
    rep = lambda a: np.repeat(a, 2, axis=0)  # noqa: E731 (two triangles per quad)
    return rep(o), rep(tu), rep(tv)


def box_quads(cx, cy, yaw, L, W, z0, z1, *, top=True, bottom=False):
    """Side walls (and top) of an oriented box as quads: L along the yaw direction."""
    d = np.array([np.cos(yaw), np.sin(yaw)])
    n = np.array([-d[1], d[0]])
    c = np.array([cx, cy])
    p = [c - d * L / 2 - n * W / 2, c + d * L / 2 - n * W / 2, c + d * L / 2 + n * W / 2,
         c - d * L / 2 + n * W / 2]  # fmt: skip
    walls = []
    for i in range(4):
        a, b = p[i], p[(i + 1) % 4]
        walls.append([[*a, z0], [*b, z0], [*b, z1], [*a, z1]])
    tops = [[[*p[0], z1], [*p[1], z1], [*p[2], z1], [*p[3], z1]]] if top else []
    bots = [[[*p[0], z0], [*p[3], z0], [*p[2], z0], [*p[1], z0]]] if bottom else []
    return (
        np.array(walls, float),
        np.array(tops, float).reshape(-1, 4, 3),
        np.array(bots, float).reshape(-1, 4, 3),
    )


_ICO_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def unit_icosphere(subdiv: int):
    """Unit icosphere (V, F) with ``subdiv`` midpoint subdivisions (cached)."""
    if subdiv in _ICO_CACHE:
        return _ICO_CACHE[subdiv]
    t = (1 + 5**0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
                 float)  # fmt: skip
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])  # fmt: skip
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(subdiv):
        edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        inv = inv.ravel()
        mid = V[uniq[:, 0]] + V[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(F)
        a, b, c = inv[:m] + len(V), inv[m : 2 * m] + len(V), inv[2 * m :] + len(V)
        V = np.concatenate([V, mid])
        F = np.concatenate([np.c_[F[:, 0], a, c], np.c_[F[:, 1], b, a], np.c_[F[:, 2], c, b],
                            np.c_[a, b, c]])  # fmt: skip
    _ICO_CACHE[subdiv] = (V, F)
    return V, F


def vertex_normals(V, F):
    """Area-weighted vertex normals."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    VN = np.zeros_like(V)
    idx = F.ravel()
    for d in range(3):  # bincount: much faster than np.add.at
        VN[:, d] = np.bincount(idx, weights=np.repeat(n[:, d], 3), minlength=len(V))
    VN /= np.maximum(np.linalg.norm(VN, axis=1, keepdims=True), 1e-12)
    return VN


def cone(cx, cy, z0, z1, r, segments=12):
    """Closed-bottom cone: apex at z1, base circle radius r at z0."""
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.c_[cx + r * np.cos(a), cy + r * np.sin(a), np.full(segments, z0)]
    V = np.concatenate([ring, [[cx, cy, z1], [cx, cy, z0]]])
    i = np.arange(segments)
    j = (i + 1) % segments
    F = np.concatenate([np.c_[i, j, np.full(segments, segments)],
                        np.c_[j, i, np.full(segments, segments + 1)]])  # fmt: skip
    return V, F


def prism(cx, cy, z0, z1, r, segments=6):
    """Open-ended vertical prism (tree trunk)."""
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    lo = np.c_[cx + r * np.cos(a), cy + r * np.sin(a), np.full(segments, z0)]
    hi = lo.copy()
    hi[:, 2] = z1
    V = np.concatenate([lo, hi])
    i = np.arange(segments)
    j = (i + 1) % segments
    F = np.concatenate([np.c_[i, j, j + segments], np.c_[i, j + segments, i + segments]])
    return V, F
