"""Buildings of the synthetic world and their lots: houses with gabled roofs (chimneys, solar
panels) and flat-roofed blocks (roof boxes) along the roads of the settlement, driveways,
patios, garden beds, hedges, sheds and parking lots, and the buildings that changed between the
LiDAR epoch and the video (new, removed)."""

from __future__ import annotations

import numpy as np

from . import materials as M
from .areas import OCC_BUILDING, OCC_HARD, OCC_SOFT, Area, rect
from .assembly import Assembly
from .meshes import MAP_FRAME, MAP_TRIPLANAR, box_quads
from .rng import stream
from .roads import ROAD_COUNTRY, ROAD_TRACK, Roads
from .textures import PALETTE
from .vehicles import car

__all__ = ["place_houses"]


def place_houses(b: Assembly, ar: Area, roads: Roads, rng) -> None:
    """Houses and blocks along the settlement's roads with their lots, then the houses only the
    LiDAR saw."""
    lid = b.p.lidar
    placed = _footprints(ar, roads, rng)
    n = len(placed)
    new = rng.random(n) < lid.new_building_frac
    for k, (c, yaw, W, D, large, side, nrm, s, off) in enumerate(placed):
        epochs = ("video",) if new[k] else ("video", "lidar")
        change = "new" if new[k] else "none"
        _house(b, rng, c, yaw, W, D, large, epochs, change)
        _lot(b, ar, roads, rng, c, yaw, W, D, large, side, nrm, s, off)
    _removed_houses(b, ar, roads, rng, int(round(lid.removed_building_frac * n)))


def _footprints(ar: Area, roads: Roads, rng) -> list[tuple]:
    """Lots along the roads (both sides) that get a building, marked in the occupancy raster:
    (centre, yaw, W, D, large, side, road normal, segment, offset from the road axis)."""
    spec = ar.spec
    placed = []
    for s in range(roads.n):
        if roads.kind[s] == ROAD_COUNTRY:
            continue
        if roads.kind[s] == ROAD_TRACK and spec.layout != "wild":
            continue
        A, L, d, nrm, yaw = roads.segment(s)
        t = rng.uniform(3, 10)
        while t < L - 4:
            base = A + d * t
            for side in (-1, 1):
                if not ar.in_settlement(np.array([base[0]]), np.array([base[1]]))[0]:
                    continue
                if rng.random() > spec.house_prob:
                    continue
                large = rng.random() < spec.large_building_prob
                if large:
                    W, D = rng.uniform(24, 44), rng.uniform(12, 16)
                    setback = rng.uniform(8, 13)
                else:
                    W, D = rng.uniform(8, 12), rng.uniform(9, 13)
                    setback = rng.uniform(3, 7)
                off = roads.hw[s] + roads.sidewalk[s] + setback + D / 2
                c = base + side * nrm * off
                foot = rect(*c, yaw, W + 3.0, D + 3.0)
                if not ar.is_free(foot):
                    continue
                ar.fill("occ", rect(*c, yaw, W + 1.0, D + 1.0), OCC_HARD, bits=True)
                ar.fill("occ", rect(*c, yaw, W, D), OCC_BUILDING, bits=True)
                placed.append((c, yaw, W, D, large, side, nrm, s, off))
            t += rng.uniform(14, 20) if spec.layout == "grid" else rng.uniform(18, 30)
    return placed


def _lot(b: Assembly, ar: Area, roads: Roads, rng, c, yaw, W, D, large, side, nrm, s, off):
    """The lot of a building: parking (blocks) or driveway, patio, beds, hedges and a shed."""
    # driveway / parking and a garden
    front = c - side * nrm * (D / 2)
    edge = c - side * nrm * (off - roads.hw[s])
    mid = (front + edge) / 2
    dl = np.linalg.norm(front - edge)
    if large:
        ar.fill("cover", rect(*(mid + 0.0), yaw, W, dl), M.PARKING)
        ar.fill("occ", rect(*mid, yaw, W, dl), OCC_SOFT, bits=True)
        _park_lot(b, ar, rng, mid, yaw, W, dl)
        return
    sh = rng.uniform(-0.3, 0.3) * W
    dm = mid + np.array([np.cos(yaw), np.sin(yaw)]) * sh
    ar.fill("cover", rect(*dm, yaw + np.pi / 2, dl, 3.2), M.PAVEMENT)
    ar.fill("occ", rect(*dm, yaw + np.pi / 2, dl, 3.2), OCC_SOFT, bits=True)
    if rng.random() < 0.4 and dl > 6:
        car(b, rng, dm, yaw + np.pi / 2, ("video",), "moved")
    dvec = np.array([np.cos(yaw), np.sin(yaw)])
    if rng.random() < 0.7:  # patio behind the house and a path into the garden
        pd = rng.uniform(2.5, 4.0)
        pw = rng.uniform(3.0, 0.7 * W)
        pc = c + side * nrm * (D / 2 + pd / 2) + dvec * rng.uniform(-0.2, 0.2) * W
        ar.fill(
            "cover",
            rect(*pc, yaw, pw, pd),
            M.PAVEMENT if rng.random() < 0.7 else M.GRAVEL,
        )
        if rng.random() < 0.5:
            pl = rng.uniform(5, 12)
            ar.fill(
                "cover",
                rect(*(pc + side * nrm * (pd / 2 + pl / 2)), yaw + np.pi / 2, pl, 0.9),
                M.PAVEMENT,
            )
    for _ in range(rng.poisson(1.2)):  # flower and vegetable beds
        bc = (
            c
            + side * nrm * (D / 2 + rng.uniform(3, 12))
            + dvec * rng.uniform(-0.6, 0.6) * W
        )
        ar.fill(
            "cover",
            rect(
                *bc,
                yaw + rng.choice([0, np.pi / 2]),
                rng.uniform(2, 7),
                rng.uniform(0.8, 2.5),
            ),
            M.SOIL,
        )
    if rng.random() < 0.35:  # front hedge along the street
        hc = (
            c
            - side * nrm * (off - roads.hw[s] - roads.sidewalk[s] - 0.9)
            + dvec * (W / 4 + 2)
        )
        _hedge(b, ar, rng, hc, yaw, W / 2 + 1.5)
    if rng.random() < 0.3:
        sp = (
            c
            + side * nrm * (D / 2 + rng.uniform(6, 10))
            + np.array([np.cos(yaw), np.sin(yaw)]) * rng.uniform(-3, 3)
        )
        foot = rect(*sp, yaw, 3.2, 2.6)
        if ar.is_free(foot):
            ar.fill("occ", foot, OCC_HARD, bits=True)
            ar.fill("occ", rect(*sp, yaw, 3.0, 2.4), OCC_BUILDING, bits=True)
            _shed(b, rng, sp, yaw, ("video", "lidar"))
    if rng.random() < 0.4:  # hedge on a lot boundary
        hp = c + side * nrm * (D / 2 + 6) + dvec * (W / 2 + 3.5) * rng.choice([-1, 1])
        _hedge(b, ar, rng, hp, yaw + np.pi / 2, rng.uniform(8, 16))


def _removed_houses(b: Assembly, ar: Area, roads: Roads, rng, n_removed: int) -> None:
    """Buildings that stood in the LiDAR epoch and are gone in the video (up to 200 tries)."""
    tries = 0
    while n_removed > 0 and tries < 200:
        tries += 1
        s = int(rng.integers(roads.n))
        if roads.kind[s] in (ROAD_COUNTRY, ROAD_TRACK):
            continue
        A, L, d, nrm, _ = roads.segment(s)
        base = A + d * rng.uniform(5, max(L - 5, 6))
        if not ar.in_settlement(np.array([base[0]]), np.array([base[1]]))[0]:
            continue
        W, D = rng.uniform(8, 12), rng.uniform(9, 13)
        c = base + rng.choice([-1, 1]) * nrm * (roads.hw[s] + roads.sidewalk[s] + 6 + D / 2)
        foot = rect(*c, np.arctan2(d[1], d[0]), W + 3, D + 3)
        if not ar.is_free(foot):
            continue
        ar.fill("occ", foot, OCC_HARD, bits=True)
        _house(b, rng, c, np.arctan2(d[1], d[0]), W, D, False, ("lidar",), "removed")
        ar.fill("cover", rect(*c, np.arctan2(d[1], d[0]), W, D), M.SOIL)
        n_removed -= 1


def _house(b: Assembly, rng, c, yaw, W, D, large, epochs, change):
    """A house (gabled roof) or a block (flat roof); W along the street, D deep."""
    cor = rect(*c, yaw, W, D)
    hs = b.h(cor[:, 0], cor[:, 1])
    zg = float(np.max(hs))
    z0 = float(np.min(hs)) - 0.4
    wall_col = PALETTE["wall"][rng.integers(len(PALETTE["wall"]))]
    build = _block if large else _gabled
    return build(b, rng, c, yaw, W, D, (cor, zg, z0), wall_col, epochs, change)


def _block(b: Assembly, rng, c, yaw, W, D, ground, wall_col, epochs, change):
    """A flat-roofed block with roof boxes; ``ground``: corners, highest and base height."""
    cor, zg, z0 = ground
    H = rng.uniform(9.5, 19.0)
    fh = 3.0
    wall = b.part(wall_col, (fh, rng.uniform(2.2, 3.2), rng.uniform(1.2, 1.8), 1.4))
    roof = b.part(PALETTE["roof_flat"][rng.integers(len(PALETTE["roof_flat"]))])
    ze = zg + H
    oid = b.obj("building", epochs, change, [*cor.min(0), z0, *cor.max(0), ze + 2.5])
    walls, top, _ = box_quads(*c, yaw, W, D, z0, ze)
    b.quads(walls, M.WALL, wall, epochs)
    b.quads(top, M.ROOF_FLAT, roof, epochs)
    # parapet strip and roof boxes
    for _ in range(rng.integers(2, 6)):
        bx = c + rect(0, 0, yaw, W * 0.7, D * 0.6)[rng.integers(4)] * rng.uniform(0.1, 1.0)
        L2, W2 = rng.uniform(1.5, 4), rng.uniform(1.2, 3)
        hv = b.part((172, 172, 172))
        w2, t2, _ = box_quads(*bx, yaw, L2, W2, ze - 0.1, ze + rng.uniform(0.8, 2.2))
        b.quads(w2, M.HVAC, hv, epochs)
        b.quads(t2, M.HVAC, hv, epochs)
    return oid


def _gabled(b: Assembly, rng, c, yaw, W, D, ground, wall_col, epochs, change):
    """A house with a gabled roof, maybe a chimney and solar panels."""
    cor, zg, z0 = ground
    eave = rng.uniform(5.2, 7.5) if rng.random() < 0.7 else rng.uniform(3.0, 4.0)
    ze = zg + eave
    # ridge along the longer side (usually); roof pitch 30-48 deg
    if W >= D or rng.random() < 0.3:
        Lr, Wr, yr = W, D, yaw
    else:
        Lr, Wr, yr = D, W, yaw + np.pi / 2
    pitch = np.radians(rng.uniform(30, 48))
    rh = np.tan(pitch) * Wr / 2
    zr = ze + rh
    oid = b.obj(
        "building", epochs, change, [*cor.min(0) - 0.6, z0, *cor.max(0) + 0.6, zr + 1.2]
    )
    wall = b.part(wall_col, (2.8, rng.uniform(2.6, 3.6), rng.uniform(1.0, 1.4), 1.3))
    roof = b.part(PALETTE["roof_tiles"][rng.integers(len(PALETTE["roof_tiles"]))])
    d = np.array([np.cos(yr), np.sin(yr)])
    n = np.array([-d[1], d[0]])
    cc = np.asarray(c)
    walls, _, _ = box_quads(*cc, yr, Lr, Wr, z0, ze, top=False)
    b.quads(walls, M.WALL, wall, epochs)
    # gable triangles on the two short walls
    for sgn in (-1, 1):
        e = cc + sgn * d * Lr / 2
        p1 = [*(e - n * Wr / 2), ze]
        p2 = [*(e + n * Wr / 2), ze]
        top = [*e, zr]
        V = np.array([p1, p2, top]) if sgn > 0 else np.array([p2, p1, top])
        tu = (V[1] - V[0]) / np.linalg.norm(V[1] - V[0])
        org = V[0] - np.array([0, 0, ze - z0])
        b.acc.add(V, [[0, 1, 2]], M.WALL, obj=wall, mapping=MAP_FRAME, origin=org[None],
                     tu=tu[None], tv=np.array([[0.0, 0.0, 1.0]]), epochs=epochs)  # fmt: skip
    o, og = 0.5, 0.35  # eave and gable overhangs
    drop = o * np.tan(pitch)
    planes = []
    for sgn in (-1, 1):
        e0 = [*(cc - d * (Lr / 2 + og) + sgn * n * (Wr / 2 + o)), ze - drop]
        e1 = [*(cc + d * (Lr / 2 + og) + sgn * n * (Wr / 2 + o)), ze - drop]
        r1 = [*(cc + d * (Lr / 2 + og)), zr]
        r0 = [*(cc - d * (Lr / 2 + og)), zr]
        q = [e0, e1, r1, r0] if sgn < 0 else [e1, e0, r0, r1]
        planes.append(q)
    planes = np.array(planes)
    b.quads(planes, M.ROOF_TILES, roof, epochs)
    # chimney and solar panels
    if rng.random() < 0.6:
        along = rng.uniform(-0.35, 0.35) * Lr
        acr = rng.uniform(-0.3, 0.3) * Wr
        p = cc + d * along + n * acr
        zroof = zr - abs(acr) * np.tan(pitch)
        ch = b.part((140, 72, 58))
        w2, t2, _ = box_quads(*p, yr, 0.55, 0.55, zroof - 0.3, zr + 0.9)
        b.quads(w2, M.CHIMNEY, ch, epochs)
        b.quads(t2, M.CHIMNEY, ch, epochs)
    if rng.random() < 0.3:
        sgn = rng.choice([-1, 1])
        a0, a1 = -0.35 * Lr, 0.35 * Lr
        s0, s1 = 0.2 * Wr / 2, 0.85 * Wr / 2
        z = lambda s_: zr - s_ * np.tan(pitch) + 0.08  # noqa: E731
        q = [[*(cc + d * a0 + sgn * n * s1), z(s1)], [*(cc + d * a1 + sgn * n * s1), z(s1)],
             [*(cc + d * a1 + sgn * n * s0), z(s0)], [*(cc + d * a0 + sgn * n * s0), z(s0)]]  # fmt: skip
        if sgn > 0:
            q = [q[1], q[0], q[3], q[2]]
        sol = b.part((30, 40, 72))
        b.quads(np.array([q]), M.SOLAR, sol, epochs)
    return oid


def _shed(b: Assembly, rng, c, yaw, epochs):
    z = float(np.min(b.h(*rect(*c, yaw, 3, 2.4).T))) - 0.2
    zt = float(np.max(b.h(*rect(*c, yaw, 3, 2.4).T))) + rng.uniform(2.0, 2.6)
    part = b.part(PALETTE["shed"][rng.integers(len(PALETTE["shed"]))], (9, 99, 0, 0))
    roof = b.part(PALETTE["roof_flat"][rng.integers(len(PALETTE["roof_flat"]))])
    cor = rect(*c, yaw, 3, 2.4)
    b.obj("shed", epochs, "none", [*cor.min(0), z, *cor.max(0), zt])
    w, t, _ = box_quads(*c, yaw, 3.0, 2.4, z, zt)
    b.quads(w, M.SHED, part, epochs)
    b.quads(t, M.ROOF_FLAT, roof, epochs)


def _hedge(b: Assembly, ar, rng, c, yaw, L):
    cor = rect(*c, yaw, L, 0.9)
    if not ar.is_free(cor, OCC_HARD):
        return
    ar.fill("occ", cor, OCC_SOFT | OCC_BUILDING, bits=True)
    z = float(np.min(b.h(*cor.T))) - 0.2
    zt = float(np.max(b.h(*cor.T))) + rng.uniform(1.2, 1.9)
    part = b.part(PALETTE["bush"][rng.integers(len(PALETTE["bush"]))])
    b.obj("hedge", ("video", "lidar"), "none", [*cor.min(0), z, *cor.max(0), zt])
    w, t, _ = box_quads(*c, yaw, L, 0.9, z, zt)
    for q in (w, t):
        b.quads(q, M.BUSH, part, ("video", "lidar"), mapping=MAP_TRIPLANAR)


def _park_lot(b: Assembly, ar, rng, mid, yaw, W, dl):
    d = np.array([np.cos(yaw), np.sin(yaw)])
    n = np.array([-d[1], d[0]])
    for k in range(int(W // 2.6)):
        if rng.random() < 0.55:
            p = mid + d * (-W / 2 + 1.3 + k * 2.6) + n * rng.uniform(-0.2, 0.2) * dl
            car(b, rng, p, yaw + np.pi / 2 + rng.normal(0, 0.03), ("video",), "moved")
        if rng.random() < 0.5:
            p = mid + d * (-W / 2 + 1.3 + k * 2.6) + n * rng.uniform(-0.2, 0.2) * dl
            car(b, stream(b.seed, "lidar-cars", ar.spec.name, k, float(p[0])), p,
                      yaw + np.pi / 2, ("lidar",), "moved")  # fmt: skip
