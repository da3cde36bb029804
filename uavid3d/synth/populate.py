"""Populating an area: occupancy and ground-cover rasters, lawns, forests, then houses, trees and
parked cars (in that order: each avoids what is already there), then the ground's contact
shadows. Every draw comes from the area's "populate" stream in a fixed order."""

from __future__ import annotations

import cv2
import numpy as np

from . import materials as M
from .areas import OCC_BUILDING, OCC_HARD, Area, circle, grid_point, rect
from .assembly import Assembly
from .buildings import place_houses
from .rng import stream
from .roads import Roads
from .vegetation import plant_trees
from .vehicles import park_vehicles

__all__ = ["populate"]


def populate(b: Assembly, ar: Area, roads: Roads, lakes, paths=None) -> None:
    """Fill ``ar`` with objects; ``paths`` (N, 2) are the flights' horizontal tracks."""
    spec = ar.spec
    n_occ = int(np.ceil(2 * ar.half / ar.res_occ))
    n_cov = int(np.ceil(2 * ar.half / ar.res_cover))
    ar.occ = np.zeros((n_occ, n_occ), np.uint8)
    ar.cover = np.zeros((n_cov, n_cov), np.uint8)
    rng = stream(b.seed, "populate", spec.name)
    _obstacles(b, ar, roads, lakes)
    _lawns(ar, roads)
    # forests first (outside the settlement), so houses do not land in them
    for k in range(spec.forest_patches):
        _forest(ar, rng, k, lakes, paths)
    if spec.layout in ("grid", "rural", "village", "wild"):
        place_houses(b, ar, roads, rng)
    plant_trees(b, ar, roads, rng)
    park_vehicles(b, ar, roads)
    # ambient occlusion of the ground around buildings and hedges (contact shadows)
    foot = ((ar.occ & OCC_BUILDING) > 0).astype(np.float32)
    blur = cv2.GaussianBlur(foot, (0, 0), 1.6 / ar.res_occ)
    ar.ao = (1.0 - 0.5 * np.clip(blur * 1.6, 0, 1)).astype(np.float32)


def _obstacles(b: Assembly, ar: Area, roads: Roads, lakes) -> None:
    """Roads, the water and its shore are hard obstacles."""
    n_occ = ar.occ.shape[0]
    for s in range(roads.n):
        A, B = roads.A[s], roads.B[s]
        L = np.linalg.norm(B - A)
        mid = (A + B) / 2
        yaw = np.arctan2(*(B - A)[::-1])
        ar.fill(
            "occ",
            rect(*mid, yaw, L + 2 * roads.hw[s], 2 * (roads.hw[s] + roads.sidewalk[s]) + 1.0),
            OCC_HARD,
            bits=True,
        )
    if lakes:
        # from the terrain, not a circle
        g = ar.x0 + (np.arange(n_occ) + 0.5) * ar.res_occ
        gy = ar.y0 + (np.arange(n_occ) + 0.5) * ar.res_occ
        GX, GY = np.meshgrid(g, gy)
        hz = b.terrain.height(GX, GY)
        for lk in lakes:
            wet = (hz < lk["level"] + 0.8) & (
                np.hypot(GX - lk["cx"], GY - lk["cy"]) < 1.6 * lk["R"]
            )
            ar.occ[wet] |= OCC_HARD


def _lawns(ar: Area, roads: Roads) -> None:
    """The settlement is lawn: its whole square (grid) or along its roads (except in the wild)."""
    spec = ar.spec
    if spec.layout == "grid":
        S = spec.settlement_m + 12.0
        ar.fill(
            "cover", [grid_point(ar, u, v) for u, v in ((-S, -S), (S, -S), (S, S), (-S, S))], M.LAWN
        )
    elif spec.layout != "wild":
        for s in range(roads.n):
            A, B = roads.A[s], roads.B[s]
            mid = (A + B) / 2
            if np.hypot(mid[0] - ar.cx, mid[1] - ar.cy) > spec.settlement_m:
                continue
            yaw = np.arctan2(*(B - A)[::-1])
            ar.fill("cover", rect(*mid, yaw, np.linalg.norm(B - A) + 10, 70.0), M.LAWN)


def _forest(ar: Area, rng, k: int, lakes, paths) -> None:
    """Forest patch ``k``: up to 30 tries for a centre off the settlement, lakes and flights."""
    spec = ar.spec
    r = spec.forest_radius_m * rng.uniform(0.7, 1.3)
    for _ in range(30):
        # forests where the flights look (the inner part of the area) or further out,
        # not in the settlement (except in the wild) and not over a lake
        rr = 0.55 if k % 2 == 0 else 0.85
        fx, fy = (
            ar.cx + rng.uniform(-rr, rr) * ar.half,
            ar.cy + rng.uniform(-rr, rr) * ar.half,
        )
        wet = any(
            np.hypot(fx - lk["cx"], fy - lk["cy"]) < 0.9 * lk["R"] + r for lk in lakes
        )
        settled = (
            ar.in_settlement(np.array([fx]), np.array([fy]))[0] and spec.layout != "wild"
        )
        # the drone flies low: no forest right under a flight path
        under = paths is not None and len(paths) > 0
        under = under and np.min(np.hypot(paths[:, 0] - fx, paths[:, 1] - fy)) < r + 30
        if not wet and not settled and not under:
            break
    ar.forests.append((float(fx), float(fy), float(r)))
    ar.fill("cover", circle(fx, fy, r + 3, 40, rng, 0.12), M.FOREST_FLOOR)
