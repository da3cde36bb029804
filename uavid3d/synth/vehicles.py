"""Vehicles of the synthetic world: a car (body and glass boxes) and the cars parked along the
streets of an area, drawn independently for the two epochs (so they all count as moved)."""

from __future__ import annotations

import numpy as np

from . import materials as M
from .areas import Area, rect
from .assembly import Assembly
from .meshes import box_quads
from .rng import stream
from .roads import ROAD_MAIN, ROAD_STREET, Roads
from .textures import PALETTE

__all__ = ["car", "park_vehicles"]


def car(b: Assembly, rng, c, yaw, epochs, change):
    L, W = rng.uniform(4.0, 4.9), rng.uniform(1.7, 1.9)
    z = float(np.min(b.h(*rect(*c, yaw, L, W).T))) + 0.12
    col = PALETTE["car"][rng.integers(len(PALETTE["car"]))]
    body = b.part(col)
    glass = b.part((24, 29, 34))
    hb = rng.uniform(0.75, 0.95)
    hc = rng.uniform(0.5, 0.65) if rng.random() < 0.85 else rng.uniform(0.9, 1.2)
    cor = rect(*c, yaw, L, W)
    b.obj("vehicle", epochs, change, [*cor.min(0), z - 0.2, *cor.max(0), z + hb + hc])
    w, t, _ = box_quads(*c, yaw, L, W, z, z + hb)
    b.quads(w, M.CAR_BODY, body, epochs)
    b.quads(t, M.CAR_BODY, body, epochs)
    d = np.array([np.cos(yaw), np.sin(yaw)])
    cc = np.asarray(c) - d * rng.uniform(0.1, 0.4)
    lc = L * (0.52 if hc < 0.8 else 0.75)
    w, t, _ = box_quads(*cc, yaw, lc, W * 0.88, z + hb - 0.02, z + hb + hc)
    b.quads(w, M.CAR_GLASS, glass, epochs)
    b.quads(t, M.CAR_BODY, body, epochs)


def park_vehicles(b: Assembly, ar: Area, roads: Roads):
    """Parked cars along streets; the two epochs get independent sets."""
    spec = ar.spec
    for epoch in ("video", "lidar"):
        rng = stream(b.seed, "cars", ar.spec.name, epoch)
        slots = []  # (x, y, yaw, segment)
        for s in range(roads.n):
            if roads.kind[s] not in (ROAD_STREET, ROAD_MAIN):
                continue
            A, L, d, nrm, yaw = roads.segment(s)
            t = np.arange(rng.uniform(4, 8), L - 4, 6.5)
            for side in (-1, 1):
                park = rng.random(len(t)) < spec.parked_car_prob
                p = A + d * t[park, None] + side * nrm * (roads.hw[s] - 1.15)
                for q in p:
                    slots.append((q[0], q[1], yaw + (np.pi if side < 0 else 0), s))
        if not slots:
            continue
        S = np.array(slots)
        x, y, seg = S[:, 0], S[:, 1], S[:, 3].astype(np.int64)
        ok = ar.contains(x, y, 5.0) & ar.in_settlement(x, y)
        # not at junctions: the road under the car and 3 m before/after is its own
        d = np.c_[np.cos(S[:, 2]), np.sin(S[:, 2])]
        for k in (-3.0, 0.0, 3.0):
            sg, *_ = roads.query(x + k * d[:, 0], y + k * d[:, 1])
            ok &= sg == seg
        for i in np.flatnonzero(ok):
            car(b, rng, S[i, :2], S[i, 2], (epoch,), "moved")
