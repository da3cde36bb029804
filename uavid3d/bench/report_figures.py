"""The reproduction's figures (matplotlib's object API on the Agg canvas, never pyplot):

* Fig. 3, dataset analysis: per frame the coverage of the depth label (share of pixels with a
  depth, sparse and dense frames apart), the AGL and the minimum / median / maximum depth,
  as histograms over the dataset (``fig3.png``, numbers in ``analysis.json``);
* Fig. 6, error maps: one frame per scene scaled by TanDepth (top row) and by camera height
  (bottom row); AbsRel maps in the first two columns, the signed difference reference - scaled
  in the others, as the paper shows them (``fig6.png``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["dataset_analysis", "error_maps"]


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _frame_stats(sc, rec) -> dict:
    d = sc.load_depth(rec.frame_id)
    v = np.isfinite(d) & (d > 0)
    row = {"scene": sc.scene_id, "frame_id": rec.frame_id, "kind": rec.kind,
           "coverage": float(v.mean()), "agl_m": float(rec.agl_m) if np.isfinite(rec.agl_m) else None}  # fmt: skip
    if v.any():
        row.update(min_m=float(d[v].min()), median_m=float(np.median(d[v])), max_m=float(d[v].max()))
    return row


def dataset_analysis(data, out) -> dict:
    """Fig. 3 of the paper for the dataset ``data``: ``out/analysis.json`` and ``out/fig3.png``."""
    from ..store import atomic_write_json
    from .evaluate import open_scenes

    rows = [_frame_stats(sc, rec) for sc in open_scenes(data) for rec in sc.frames]
    atomic_write_json(out / "analysis.json", {"frames": rows})
    fig = _figure(13, 3.0)
    axes = fig.subplots(1, 3)
    for kind, colour in (("sparse", "tab:orange"), ("dense", "tab:blue")):
        cov = [100 * r["coverage"] for r in rows if r["kind"] == kind]
        if cov:
            axes[0].hist(cov, bins=20, range=(0, 100), alpha=0.7, color=colour, label=f"{kind} ({len(cov)})")
    axes[0].set(title="coverage of the depth labels", xlabel="% of pixels with depth", ylabel="frames")
    axes[0].legend(fontsize=8)
    agl = [r["agl_m"] for r in rows if r["agl_m"] is not None]
    axes[1].hist(agl, bins=20, color="tab:green")
    axes[1].set(title="AGL flight height", xlabel="m", ylabel="frames")
    for key, colour in (("min_m", "tab:cyan"), ("median_m", "tab:purple"), ("max_m", "tab:red")):
        vals = [r[key] for r in rows if key in r]
        if vals:
            axes[2].hist(vals, bins=30, alpha=0.6, color=colour, label=key[:-2])
    axes[2].set(title="per-frame depth", xlabel="m", ylabel="frames")
    axes[2].legend(fontsize=8)
    fig.savefig(out / "fig3.png", dpi=90)
    return {"frames": len(rows)}


def _scaled(item, scene, method, tiles, kind):
    from ..scaling import Frame

    rec, (lo, hi) = item.record, scene.meta.depth_range
    frame = Frame(rec.camera, rec.cam_from_world, agl=rec.agl_m, depth_range=(lo, hi), gt_depth=item.gt,
                  tiles=tiles, frame_id=rec.frame_id, sequence=rec.sequence, index=rec.index, kind=kind,
                  views=scene, semantic=scene.load_semantic(rec.frame_id))  # fmt: skip
    r = method.recover(item.rel, frame)
    return (np.clip(r.depth, lo, hi), r) if r.ok else (None, r)


# The paper's Fig. 6 columns: AbsRel in UAVid Germany and UFO Depth Chilia, the signed
# difference in UFO Depth Oveselu and WildUAV.
FIG6_SCENES = ("UAVid Germany", "UFO Depth Chilia", "UFO Depth Oveselu", "WildUAV")


def _fig6_scenes(scenes, n: int) -> list:
    """The first scene standing for each of :data:`FIG6_SCENES`, in its order, then others."""
    from .paper import paper_scene_of

    by = {}
    for sc in scenes:
        by.setdefault(paper_scene_of(sc), sc)
    first = [by[name] for name in FIG6_SCENES if name in by]
    return (first + [s for s in scenes if s not in first])[:n]


def _middle_frames(data, pred, max_scenes: int):
    """The middle frame (with a prediction) of each of ``max_scenes`` scenes (:func:`_fig6_scenes`)."""
    from ..metrics import resize_prediction
    from .evaluate import FrameItem, open_scenes

    for sc in _fig6_scenes(open_scenes(data), max_scenes):
        recs = [r for r in sorted(sc.frames, key=lambda r: (r.sequence, r.index)) if pred.path(sc.scene_id, r.frame_id)]
        if not recs:
            continue
        rec = recs[len(recs) // 2]
        gt = sc.load_depth(rec.frame_id)
        rel = resize_prediction(pred.load(pred.path(sc.scene_id, rec.frame_id)), gt.shape)
        yield sc, FrameItem(sc, rec, gt, rel)


def error_maps(data, pred, calibration, out, *, gdem_cache=None, max_scenes: int = 4) -> dict:
    """Fig. 6 of the paper: ``out/fig6.png`` (and the frames in ``out/frames.json``)."""
    from ..errors import InputError
    from ..geo.prepare import prepare_scene
    from ..scaling import get_method
    from ..store import atomic_write_json

    methods = [("TanDepth", get_method("tandepth", calibration=calibration)),
               ("Camera height", get_method("camera-height", calibration=calibration))]  # fmt: skip
    cols = list(_middle_frames(data, pred, max_scenes))
    fig = _figure(3.6 * max(1, len(cols)), 4.4)
    axes = np.atleast_2d(fig.subplots(2, max(1, len(cols)), squeeze=False))
    info = []
    for j, (sc, item) in enumerate(cols):
        try:
            tiles = prepare_scene(sc, cache_dir=gdem_cache)
        except InputError:
            tiles = None
        valid = np.isfinite(item.gt) & (item.gt >= sc.meta.depth_range[0]) & (item.gt <= sc.meta.depth_range[1])
        for i, (name, m) in enumerate(methods):
            m.reset()
            depth, r = _scaled(item, sc, m, tiles, pred.kind)
            ax = axes[i, j]
            ax.set_axis_off()
            if depth is None:
                ax.set_title(f"{name}: not scaled ({r.reason})", fontsize=7)
                continue
            signed = j >= 2
            err = (item.gt - depth) if signed else np.abs(depth - item.gt) / np.where(valid, item.gt, 1)
            err = np.where(valid, err, np.nan)
            im = ax.imshow(err, cmap="coolwarm" if signed else "magma", vmin=-10 if signed else 0, vmax=10 if signed else 0.2)
            fig.colorbar(im, ax=ax, shrink=0.7, label="GT - scaled (m)" if signed else "AbsRel")
            ax.set_title(f"{sc.scene_id} {item.record.frame_id}\n{name}{' (fallback ' + r.fallback + ')' if r.fallback else ''}: "
                         f"AbsRel {np.nanmean(np.abs(depth - item.gt)[valid] / item.gt[valid]):.3f}", fontsize=7)  # fmt: skip
            info.append({"scene": sc.scene_id, "frame_id": item.record.frame_id, "method": name,
                         "fallback": r.fallback or None, "signed": signed})  # fmt: skip
    fig.savefig(out / "fig6.png", dpi=90)
    atomic_write_json(out / "frames.json", {"maps": info})
    return {"maps": len(info)}
