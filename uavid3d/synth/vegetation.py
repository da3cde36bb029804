"""Vegetation of the synthetic world: garden, field, street and forest trees (deciduous crowns
of displaced lobes, conifers of stacked cones), bushes, and the trees that changed between the
LiDAR epoch and the video (new, grown, removed)."""

from __future__ import annotations

import numpy as np

from . import materials as M
from .areas import OCC_HARD, OCC_SOFT, Area, circle
from .assembly import Assembly
from .meshes import MAP_TRIPLANAR, cone, prism, unit_icosphere, vertex_normals
from .roads import ROAD_MAIN, ROAD_STREET, Roads
from .textures import PALETTE

__all__ = ["plant_trees"]


def plant_trees(b: Assembly, ar: Area, roads: Roads, rng) -> None:
    """Trees and bushes where the occupancy raster has room, in both epochs (grown, new or cut
    between them)."""
    lid = b.p.lidar
    cands = _candidates(ar, roads, rng)
    for x, y, kind, sc in cands:
        _plant(b, ar, rng, x, y, kind, sc)
    # trees cut before the video
    n_cut = int(round(lid.removed_tree_frac * len(cands)))
    for _ in range(n_cut):
        x, y = ar.cx + rng.uniform(-ar.half, ar.half), ar.cy + rng.uniform(-ar.half, ar.half)
        if ar.contains(x, y, 4.0) and ar.is_free(circle(x, y, 2.5, 8)):
            ar.fill("occ", circle(x, y, 0.8, 8), OCC_SOFT, bits=True)
            _tree(b, rng, x, y, "tree", rng.uniform(0.8, 1.1), ("lidar",), "removed")


def _candidates(ar: Area, roads: Roads, rng) -> list[tuple]:
    """Where trees and bushes could stand: (x, y, kind, scale) in gardens, fields, along streets,
    in the forests and (bushes) in the settlement and over meadows."""
    spec = ar.spec
    cands = []  # (x, y, kind, scale)
    area_ha = (2 * ar.half) ** 2 / 1e4
    # gardens and parks inside the settlement
    n = rng.poisson(spec.garden_trees_per_ha * area_ha)
    pts = np.array([ar.cx, ar.cy]) + rng.uniform(-ar.half, ar.half, (n, 2))
    ins = ar.in_settlement(pts[:, 0], pts[:, 1])
    for p in pts[ins]:
        cands.append(
            (
                p[0],
                p[1],
                "conifer" if rng.random() < spec.conifer_frac * 0.5 else "tree",
                rng.uniform(0.7, 1.15),
            )
        )
    # field trees
    n = rng.poisson(spec.field_trees_per_ha * area_ha)
    for _ in range(n):
        p = (ar.cx + rng.uniform(-ar.half, ar.half), ar.cy + rng.uniform(-ar.half, ar.half))
        cands.append((*p, "tree", rng.uniform(0.9, 1.3)))
    # street trees: rows along main roads, some along streets
    for s in range(roads.n):
        if roads.kind[s] not in (ROAD_MAIN, ROAD_STREET):
            continue
        main = roads.kind[s] == ROAD_MAIN
        if not main and rng.random() > 0.45:
            continue
        A, L, d, nrm, _ = roads.segment(s)
        for t in np.arange(rng.uniform(0, 12), L, rng.uniform(11, 16)):
            for side in (-1, 1):
                p = A + d * t + side * nrm * (roads.hw[s] + roads.sidewalk[s] + 1.4)
                if ar.contains(p[0], p[1], 3) and rng.random() < (0.75 if main else 0.5):
                    cands.append((*p, "street", rng.uniform(0.7, 0.95)))
    # forests: jittered grid
    for fx, fy, r in ar.forests:
        sp = np.sqrt(1e4 / spec.forest_trees_per_ha)
        g = np.arange(-r, r + sp, sp)
        GX, GY = np.meshgrid(g, g)
        GX = GX.ravel() + rng.uniform(-0.45, 0.45, GX.size) * sp
        GY = GY.ravel() + rng.uniform(-0.45, 0.45, GY.size) * sp
        rr = np.hypot(GX, GY)
        keep = rr < r * (1 + 0.12 * np.cos(3 * np.arctan2(GY, GX) + fx))
        for gx, gy in zip(GX[keep], GY[keep], strict=True):
            kind = "conifer" if rng.random() < spec.conifer_frac else "forest"
            cands.append((fx + gx, fy + gy, kind, rng.uniform(0.8, 1.25)))
    # bushes in the settlement
    nb = rng.poisson(spec.garden_trees_per_ha * 2.5 * area_ha)
    for _ in range(nb):
        p = (ar.cx + rng.uniform(-ar.half, ar.half), ar.cy + rng.uniform(-ar.half, ar.half))
        if ar.in_settlement(np.array([p[0]]), np.array([p[1]]))[0]:
            cands.append((*p, "bush", rng.uniform(0.6, 1.4)))
    if spec.default_cover == "meadow":  # shrubs scattered over the meadows
        for _ in range(rng.poisson(spec.field_trees_per_ha * 3 * area_ha)):
            p = (ar.cx + rng.uniform(-ar.half, ar.half), ar.cy + rng.uniform(-ar.half, ar.half))
            cands.append((*p, "bush", rng.uniform(0.8, 1.8)))
    return cands


def _plant(b: Assembly, ar: Area, rng, x, y, kind, sc) -> None:
    """One candidate, if its footprint is free: a bush, or a tree new in the video or grown
    since the LiDAR (the same tree, scaled, from one seed)."""
    lid = b.p.lidar
    if not ar.contains(x, y, 4.0):
        return
    r_need = 1.2 if kind == "bush" else (2.0 if kind in ("forest", "conifer") else 2.5)
    foot = circle(x, y, r_need, 8)
    bits = OCC_HARD if kind in ("street", "forest", "conifer") else OCC_HARD | OCC_SOFT
    if not ar.is_free(foot, bits):
        return
    ar.fill("occ", circle(x, y, 0.8 if kind != "bush" else 0.6, 8), OCC_SOFT, bits=True)
    u = rng.random()
    if kind == "bush":
        _bush(b, rng, x, y, sc, ("video", "lidar"), "none")
        return
    if u < lid.new_tree_frac:
        _tree(b, rng, x, y, kind, sc, ("video",), "new")
    else:
        seed_t = int(rng.integers(1 << 31))
        _tree(b, np.random.default_rng(seed_t), x, y, kind, sc, ("video",), "grown")
        g = lid.tree_growth * rng.uniform(0.92, 1.05)
        _tree(b, np.random.default_rng(seed_t), x, y, kind, sc * g, ("lidar",), "grown")


def _tree(b: Assembly, rng, x, y, kind, sc, epochs, change):
    z = float(b.h(x, y))
    if kind == "conifer":
        H = rng.uniform(10, 17) * sc
        r = rng.uniform(2.0, 3.0) * sc
        col = PALETTE["conifer"][rng.integers(len(PALETTE["conifer"]))]
        part = b.part(col)
        trunk = b.part((92, 72, 52))
        b.obj("tree", epochs, change, [x - r, y - r, z - 0.3, x + r, y + r, z + H])
        Vt, Ft = prism(x, y, z - 0.3, z + 0.3 * H, 0.22 * sc)
        b.acc.add(Vt, Ft, M.TRUNK, obj=trunk, mapping=MAP_TRIPLANAR, epochs=epochs)
        for z0f, z1f, rf in ((0.2, 0.7, 1.0), (0.45, 0.88, 0.75), (0.68, 1.0, 0.5)):
            V, F = cone(x, y, z + z0f * H, z + z1f * H, r * rf * rng.uniform(0.9, 1.1), 14)
            V[:-2, :2] += rng.normal(0, 0.12 * r, (len(V) - 2, 2))
            VN = vertex_normals(V, F)
            b.acc.add(V, F, M.CONIFER, obj=part, mapping=MAP_TRIPLANAR, VN=VN, epochs=epochs)
        return
    if kind == "forest":
        H = rng.uniform(12, 20) * sc
        rh = rng.uniform(3.0, 4.5) * sc
    elif kind == "street":
        H = rng.uniform(9, 13) * sc
        rh = rng.uniform(3.0, 4.2) * sc
    else:
        H = rng.uniform(7, 15) * sc
        rh = rng.uniform(2.4, 4.8) * sc
    rv = rh * rng.uniform(0.75, 1.05)
    zc = z + H - rv
    col = PALETTE["canopy"][rng.integers(len(PALETTE["canopy"]))]
    col = tuple(np.clip(np.array(col) * rng.uniform(0.85, 1.15), 0, 255))
    part = b.part(col)
    trunk = b.part((92, 72, 52))
    b.obj(
        "tree",
        epochs,
        change,
        [x - rh * 1.3, y - rh * 1.3, z - 0.3, x + rh * 1.3, y + rh * 1.3, z + H],
    )
    Vt, Ft = prism(x, y, z - 0.3, zc, 0.18 + 0.03 * rh)
    b.acc.add(Vt, Ft, M.TRUNK, obj=trunk, mapping=MAP_TRIPLANAR, epochs=epochs)
    # lumpy crown: a few overlapping lobes, each displaced
    n_lobes = 2 if kind == "forest" else int(rng.integers(3, 6))
    Vs, Fs = unit_icosphere(1)
    Vl, Fl, Nl = [], [], []
    off = 0
    for k in range(n_lobes):
        if k == 0:
            cen, rr = np.zeros(3), 1.0
        else:
            dvec = rng.normal(size=3) * [1, 1, 0.5]
            dvec /= np.linalg.norm(dvec)
            cen, rr = dvec * rng.uniform(0.35, 0.55), rng.uniform(0.55, 0.75)
        disp = 1 + rng.normal(0, 0.07, len(Vs))
        V = (Vs * (disp * rr)[:, None] + cen) * [rh, rh, rv] + [x, y, zc]
        Vl.append(V)
        Fl.append(Fs + off)
        Nl.append(vertex_normals(V, Fs))
        off += len(V)
    V, F = np.concatenate(Vl), np.concatenate(Fl)
    b.acc.add(
        V, F, M.CANOPY, obj=part, mapping=MAP_TRIPLANAR, VN=np.concatenate(Nl), epochs=epochs
    )


def _bush(b: Assembly, rng, x, y, sc, epochs, change):
    z = float(b.h(x, y))
    r = rng.uniform(0.8, 1.6) * sc
    hv = r * rng.uniform(0.6, 0.9)
    col = PALETTE["bush"][rng.integers(len(PALETTE["bush"]))]
    part = b.part(col)
    b.obj("bush", epochs, change, [x - r, y - r, z - 0.3, x + r, y + r, z + 1.6 * hv])
    Vs, Fs = unit_icosphere(1)
    disp = 1 + rng.normal(0, 0.06, len(Vs))
    V = Vs * disp[:, None] * [r, r * rng.uniform(0.7, 1.0), hv] + [x, y, z + 0.6 * hv]
    b.acc.add(V, Fs, M.BUSH, obj=part, mapping=MAP_TRIPLANAR, VN=vertex_normals(V, Fs),
                 epochs=epochs)  # fmt: skip
