"""``plot(sample, prediction=None)``: a figure of a sample (and a prediction) for a quick look.

Uses matplotlib's object API with the Agg canvas, never pyplot: no global backend switch, no
display needed, safe in DataLoader workers and on headless machines.
"""

from __future__ import annotations

import numpy as np

__all__ = ["plot"]


def _hw(a):
    a = np.asarray(a)
    return a[0] if a.ndim == 3 else a


def plot(sample: dict, prediction=None, *, title: str | None = None, cmap: str = "turbo",
         max_depth: float | None = None):  # fmt: skip
    """Figure with the image, the GT depth (invalid pixels blank) and, given ``prediction``
    ((H, W) or (1, H, W) metric depth), the prediction and its absolute relative error.

    Returns a ``matplotlib.figure.Figure`` (Agg canvas): ``fig.savefig(path)`` writes it.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = []
    if "image" in sample:
        panels.append(("image", np.clip(np.asarray(sample["image"]).transpose(1, 2, 0), 0, 1)))
    gt = None
    if "depth" in sample:
        gt = _hw(sample["depth"]).astype(np.float32)
        panels.append(("depth [m]", np.where(gt > 0, gt, np.nan)))
    if prediction is not None:
        pred = _hw(prediction).astype(np.float32)
        panels.append(("prediction [m]", pred))
        if gt is not None and gt.shape == pred.shape:
            with np.errstate(divide="ignore", invalid="ignore"):
                err = np.where(gt > 0, np.abs(pred - gt) / gt, np.nan)
            panels.append(("abs. rel. error", err))
    if not panels:
        raise ValueError("sample has neither image nor depth to plot")
    depths = [p for n, p in panels if n.endswith("[m]")]
    vmax = max_depth or (max(float(np.nanpercentile(d, 99)) for d in depths
                             if np.isfinite(d).any()) if any(np.isfinite(d).any() for d in depths)
                         else 1.0)  # fmt: skip
    fig = Figure(figsize=(4.0 * len(panels), 2.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (name, arr) in zip(axes, panels, strict=True):
        if name == "image":
            ax.imshow(arr)
        elif name.endswith("[m]"):
            fig.colorbar(ax.imshow(arr, cmap=cmap, vmin=0, vmax=vmax), ax=ax, shrink=0.8)
        else:
            fig.colorbar(ax.imshow(arr, cmap="magma", vmin=0, vmax=0.25), ax=ax, shrink=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_axis_off()
    head = title or " / ".join(str(sample[k]) for k in ("scene", "frame") if k in sample)
    if head:
        fig.suptitle(head, fontsize=10)
    return fig
