"""Source-view selection and per-view depth ranges from the sparse model."""

from __future__ import annotations

import numpy as np

from ..camera import camera_center, transform_points
from .colmap_io import WorkspaceModel

__all__ = ["view_points", "select_sources", "depth_range"]


def view_points(model: WorkspaceModel, name: str, max_points: int = 4000) -> np.ndarray:
    """World points seen by ``name``: its observed sparse points, else the sparse points in
    front of it and inside its image. At most ``max_points`` (evenly thinned)."""
    rows = model.observations.get(name)
    if rows is None or len(rows) < 20:
        P = model.points
        if len(P):
            pc = transform_points(model.poses[name], P)
            cam = model.cameras[name]
            front = pc[:, 2] > 1e-6
            uv = cam.project(np.where(front[:, None], pc, 1.0))
            ok = front & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0)
            ok &= uv[:, 1] < cam.height
            rows = np.flatnonzero(ok)
        else:
            rows = np.zeros(0, np.int64)
    if len(rows) > max_points:
        rows = rows[np.linspace(0, len(rows) - 1, max_points).astype(np.int64)]
    return model.points[rows]


def select_sources(model: WorkspaceModel, ref: str, candidates: list[str], n: int = 4, *,
                   min_angle_deg: float = 1.0, opt_angle_deg: float = 4.0,
                   max_angle_deg: float = 25.0, min_overlap: float = 0.3) -> list[str]:  # fmt: skip
    """Up to ``n`` source views for ``ref``, chosen greedily.

    A candidate's score is the fraction of ``ref``'s sparse points inside its image times a
    weight of the triangulation angle (median over those points): rising to 1 at
    ``opt_angle_deg``, falling slowly beyond, zero outside [``min_angle_deg``,
    ``max_angle_deg``]. Each pick divides the score of candidates that look at the scene from
    nearly the same direction as the picked one, so the sources spread around the reference
    (behind and ahead in forward flight: a surface occluded in one direction is seen in the
    other). Without sparse points: the nearest cameras."""
    cands = [c for c in candidates if c != ref]
    X = view_points(model, ref)
    Cr = camera_center(model.poses[ref])
    if len(X) < 10:
        d = [np.linalg.norm(camera_center(model.poses[c]) - Cr) for c in cands]
        return [cands[i] for i in np.argsort(d)[:n]]
    centre = np.median(X, axis=0)
    vr = X - Cr
    vr /= np.linalg.norm(vr, axis=1, keepdims=True)
    base, dirs = [], []
    for c in cands:
        T, cam = model.poses[c], model.cameras[c]
        pc = transform_points(T, X)
        front = pc[:, 2] > 1e-6
        uv = cam.project(np.where(front[:, None], pc, 1.0))
        ok = front & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        Cc = camera_center(T)
        dv = Cc - centre
        dirs.append(dv / max(np.linalg.norm(dv), 1e-12))
        frac = ok.mean()
        if frac < min_overlap:
            base.append(0.0)
            continue
        vc = X[ok] - Cc
        vc /= np.linalg.norm(vc, axis=1, keepdims=True)
        ang = np.degrees(np.median(np.arccos(np.clip((vr[ok] * vc).sum(1), -1, 1))))
        if ang < min_angle_deg or ang > max_angle_deg:
            base.append(0.0)
            continue
        w = ang / opt_angle_deg if ang < opt_angle_deg else opt_angle_deg / ang
        base.append(frac * w)
    base = np.asarray(base)
    dirs = np.asarray(dirs).reshape(-1, 3)
    score = base.copy()
    chosen: list[int] = []
    sigma = np.radians(opt_angle_deg) / 2
    while len(chosen) < n and len(cands) and score.max() > 0:
        i = int(np.argmax(score))
        chosen.append(i)
        score[i] = 0
        # Views within ~opt_angle/2 of the picked direction lose up to 2/3 of their score.
        ang = np.arccos(np.clip(dirs @ dirs[i], -1, 1))
        score *= 1.0 - (2.0 / 3.0) * np.exp(-0.5 * (ang / sigma) ** 2)
    return [cands[i] for i in chosen]


def depth_range(model: WorkspaceModel, name: str, *, lo_pct=1.0, hi_pct=99.0, margin=(0.75, 1.3),
                fallback=(1.0, 1000.0), clip=None) -> tuple[float, float]:  # fmt: skip
    """z-depth range of ``name`` from its sparse points (percentiles widened by ``margin``),
    ``fallback`` when it has fewer than 20; optionally clipped to ``clip``."""
    X = view_points(model, name)
    z = transform_points(model.poses[name], X)[:, 2] if len(X) else np.zeros(0)
    z = z[z > 0]
    if len(z) < 20:
        lo, hi = fallback
    else:
        lo = float(np.percentile(z, lo_pct)) * margin[0]
        hi = float(np.percentile(z, hi_pct)) * margin[1]
    if clip is not None:
        lo, hi = max(lo, clip[0]), min(hi, clip[1])
    if not hi > lo:
        lo, hi = fallback
    return float(lo), float(hi)
