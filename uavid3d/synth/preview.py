"""``--preview``: one PNG per generated world - a frame, its GT depth with a colour bar, the
UAVid labels, the LiDAR and GDEM projected into the frame (shared projector, occlusion test),
and a map of the area with the flights and GCPs (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..project import project_points

__all__ = ["write_preview"]

_ASPRS_COLORS = {
    1: (0.9, 0.2, 0.9),
    2: (0.85, 0.65, 0.3),
    5: (0.1, 0.8, 0.1),
    6: (0.9, 0.1, 0.1),
    9: (0.2, 0.4, 1.0),
}


def write_preview(
    path: Path, world, camera, f: dict, fr, scans: dict, gd: dict, renderer=None
) -> None:
    """Six panels for frame ``f`` (its render ``fr``): image, GT depth, labels, LiDAR, GDEM and
    a map of the area."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..store import atomic_write_bytes

    fig, ax = plt.subplots(2, 3, figsize=(18, 7.2), dpi=110)
    ax = ax.ravel()
    _frame_panels(fig, ax, world.preset, f, fr)
    _lidar_panel(ax[3], scans[f["area"]], camera, f["pose"], fr)
    _gdem_panel(fig, ax[4], world, camera, f["pose"], fr, gd)
    _map_panel(ax[5], world, f, renderer)
    for a in ax[:5]:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _frame_panels(fig, ax, p, f: dict, fr) -> None:
    """The frame, its GT depth with a colour bar and its UAVid labels."""
    lo, hi = p.depth_range
    ax[0].imshow(fr.rgb)
    ax[0].set_title(f"{p.name}: {f['image']}")
    d = np.where(fr.depth > 0, fr.depth, np.nan)
    im = ax[1].imshow(d, cmap="turbo", vmin=lo, vmax=hi)
    fig.colorbar(im, ax=ax[1], fraction=0.025, pad=0.01, label="GT z-depth [m]")
    ax[1].set_title(
        f"GT depth (range {lo:.0f}-{hi:.0f} m, {np.nanmin(d):.0f}-{np.nanmax(d):.0f} m in frame)"
    )
    ax[2].imshow(fr.labels)
    ax[2].set_title("UAVid labels")


def _lidar_panel(ax, scan: dict, camera, T, fr) -> None:
    """LiDAR (older epoch) through the projector, coloured by ASPRS class."""
    res = project_points(scan["xyz"].astype(np.float32), camera, T, return_index=True)
    v, u = np.nonzero(res.index >= 0)
    cls = scan["cls"][res.index[v, u]]
    col = np.array([_ASPRS_COLORS.get(int(c), (1, 1, 1)) for c in range(256)])[cls]
    ax.imshow((fr.rgb * 0.45).astype(np.uint8))
    stride = max(1, len(u) // 40000)
    ax.scatter(
        u[::stride], v[::stride], s=0.5 * 1024.0 / camera.width, c=col[::stride], linewidths=0
    )
    ax.set_title("LiDAR (older epoch): ground, vegetation, building, water, other")


def _gdem_panel(fig, ax, world, camera, T, fr, gd: dict) -> None:
    """GDEM posts: ellipsoidal -> orthometric with the stated geoid offset, then projected."""
    p = world.preset
    H, W = gd["heights"].shape
    lat = gd["lat_top"] - gd["dlat"] * np.arange(H)
    lon = gd["lon0"] + gd["dlon"] * np.arange(W)
    LON, LAT = np.meshgrid(lon, lat)
    x, y = world.from_lonlat(LON.ravel(), LAT.ravel())
    z = gd["heights"].ravel().astype(np.float64) - p.geo.geoid_offset_m
    pts = np.c_[x, y, z]
    res = project_points(pts, camera, T, window=None, return_index=True)
    v, u = np.nonzero(res.index >= 0)
    gz = res.depth[v, u]
    gt = fr.depth[v, u]
    ax.imshow((fr.rgb * 0.55).astype(np.uint8))
    sc = ax.scatter(u, v, c=np.where(gt > 0, gz - gt, np.nan), cmap="coolwarm", vmin=-8, vmax=8,
                    s=28, edgecolors="k", linewidths=0.4)  # fmt: skip
    fig.colorbar(sc, ax=ax, fraction=0.025, pad=0.01, label="GDEM depth - GT depth [m]")
    ax.set_title(
        f"GDEM posts (raw, {len(u)} in view; datum offset {p.geo.geoid_offset_m} m removed)"
    )


def _map_panel(ax, world, f: dict, renderer) -> None:
    """A top-down orthographic render of the area, the flights, the GCPs, this frame."""
    from .render import Renderer

    p, T = world.preset, f["pose"]
    ar = world.area(f["area"])
    size = 2 * min(ar.half, 260.0)
    mx0, my0 = ar.cx - size / 2, ar.cy - size / 2
    ortho = (renderer or Renderer(world)).render_ortho(mx0, my0, size, 480)
    ext = (mx0, mx0 + size, my0, my0 + size)
    ax.imshow(ortho, extent=ext)
    for s in p.sequences:
        if s.area != f["area"]:
            continue
        c = world.plans[s.name]["xy"]
        ax.plot(c[:, 0], c[:, 1], "-", lw=2, label=s.name)
    for g in world.gcps:
        if g["area"] == f["area"]:
            ax.plot(g["x"], g["y"], "r^", ms=6)
    C = -T[:3, :3].T @ T[:3, 3]
    ax.plot(C[0], C[1], "wo", ms=6, mec="k")
    ax.legend(loc="upper right", fontsize=7)
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_title(f"area {f['area']} from above: flights, GCPs (red), this frame (white) [m]")
    ax.set_aspect("equal")
