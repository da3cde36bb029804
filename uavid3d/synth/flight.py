"""UAVid-like flights: oblique video (45 deg pitch, 40-50 m AGL) sampled at ``fps``, as a forward
flight with a gentle curve or an orbit around a ground point. Conventions:
``docs/conventions.md`` (heading clockwise from north = world +y; pitch below the horizon).

The drone flies at a constant barometric height above its take-off point, which lies on the
ground straight below the first frame (so frame 0 is "at known height" for the altitude sync).
"""

from __future__ import annotations

import numpy as np

from ..camera import Camera, look_at
from .presets import CameraSpec, SequenceSpec

__all__ = ["plan_horizontal", "view_reach", "make_camera", "camera_poses", "rotation_from_angles"]


def make_camera(spec: CameraSpec) -> Camera:
    H, W = spec.size
    return Camera.from_fov(spec.hfov_deg, W, H)


def vfov_deg(spec: CameraSpec) -> float:
    H, W = spec.size
    return float(np.degrees(2 * np.arctan(np.tan(np.radians(spec.hfov_deg) / 2) * H / W)))


def view_reach(seq: SequenceSpec, cam: CameraSpec) -> float:
    """Horizontal distance out to which a frame sees the ground (upper image corners)."""
    low = seq.pitch_deg - vfov_deg(cam) / 2
    d = seq.agl_m / np.tan(np.radians(max(low, 6.0)))
    return float(min(d, 1500.0) * np.hypot(1.0, np.tan(np.radians(cam.hfov_deg) / 2)) * 0.9 + 30.0)


def _smooth_jitter(rng, n, amp_deg):
    """Smooth gimbal wobble: two sinusoids per angle with random periods and phases."""
    i = np.arange(n)
    out = np.zeros(n)
    for _ in range(2):
        per = rng.uniform(8, 25)
        out += amp_deg * 0.7 * np.sin(2 * np.pi * i / per + rng.uniform(0, 2 * np.pi))
    return out


def plan_horizontal(seq: SequenceSpec, center, grid_angle: float, rng) -> dict:
    """Horizontal path and attitude of a sequence (heights come later from the terrain)."""
    n = int(seq.frames)
    ds = seq.speed_mps / seq.fps
    c = np.asarray(center, dtype=np.float64) + np.asarray(seq.offset_m, dtype=np.float64)
    if seq.heading_deg is None:
        # along the street grid (grid angle is from +x, heading clockwise from +y): a random
        # one of the four directions, or, for a path away from the centre, the one that looks
        # toward the centre (where the settlement is)
        options = 90.0 - np.degrees(grid_angle) + 90.0 * np.arange(4)
        k = int(rng.integers(4))
        off = np.asarray(seq.offset_m, dtype=np.float64)
        if np.hypot(*off) > 1.0:
            hr = np.radians(options)
            k = int(np.argmax(np.sin(hr) * -off[0] + np.cos(hr) * -off[1]))
        h0 = float(options[k])
    else:
        h0 = float(seq.heading_deg)
    jit = [_smooth_jitter(rng, n, seq.jitter_deg) for _ in range(3)]
    if seq.kind == "forward":
        frac = np.linspace(-0.5, 0.5, n) if n > 1 else np.zeros(1)
        heading = h0 + seq.curve_deg * frac * rng.choice([-1, 1])
        hr = np.radians(heading)
        steps = ds * np.c_[np.sin(hr), np.cos(hr)]
        xy = np.concatenate([[[0.0, 0.0]], np.cumsum(steps[:-1], axis=0)])
        xy += c - xy.mean(axis=0)
        target = None
    elif seq.kind == "orbit":
        R = seq.agl_m / np.tan(np.radians(seq.pitch_deg))
        th0 = rng.uniform(0, 2 * np.pi)
        sgn = rng.choice([-1, 1])
        th = th0 + sgn * ds / R * np.arange(n)
        xy = c + R * np.c_[np.cos(th), np.sin(th)]
        to_c = c - xy
        heading = np.degrees(np.arctan2(to_c[:, 0], to_c[:, 1]))
        target = c.tolist()
    else:
        raise ValueError(f"sequence {seq.name}: unknown kind {seq.kind!r} (forward or orbit)")
    return {
        "xy": xy,
        "heading_deg": np.mod(heading + jit[0], 360.0),
        "pitch_deg": seq.pitch_deg + jit[1],
        "roll_deg": jit[2] * 0.6,
        "time_s": np.arange(n) / seq.fps,
        "target": target,
    }


def rotation_from_angles(center, heading_deg, pitch_deg, roll_deg) -> np.ndarray:
    """``cam_from_world`` of a camera at ``center`` with heading (clockwise from +y), pitch
    (below the horizon) and roll (positive = right side down), as :func:`camera.pose_angles`."""
    h, p, r = np.radians([heading_deg, pitch_deg, roll_deg])
    f = np.array([np.sin(h) * np.cos(p), np.cos(h) * np.cos(p), -np.sin(p)])
    T = look_at(np.asarray(center, float), np.asarray(center, float) + f)
    R = T[:3, :3]
    x, y = R[0].copy(), R[1].copy()
    R[0] = np.cos(r) * x + np.sin(r) * y
    R[1] = -np.sin(r) * x + np.cos(r) * y
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(center, float)
    return T


def camera_poses(world, seq: SequenceSpec) -> dict:
    """Poses of a sequence over the world's terrain: constant height above the take-off point
    (raised where the terrain under the path would bring the drone below 80 % of its AGL)."""
    plan = world.plans[seq.name]
    xy = plan["xy"]
    ground = world.surface_height(xy[:, 0], xy[:, 1])
    z_home = float(ground[0])
    rel = seq.agl_m + max(0.0, float(np.max(ground - z_home)) - 0.2 * seq.agl_m)
    z = z_home + rel
    poses = []
    for i in range(len(xy)):
        C = np.array([xy[i, 0], xy[i, 1], z])
        poses.append(rotation_from_angles(C, plan["heading_deg"][i], plan["pitch_deg"][i],
                                          plan["roll_deg"][i]))  # fmt: skip
    return {
        "poses": poses,
        "centers": np.c_[xy, np.full(len(xy), z)],
        "agl": z - ground,
        "time_s": plan["time_s"],
        "home": np.array([xy[0, 0], xy[0, 1], z_home]),
        "rel_alt": rel,
    }
