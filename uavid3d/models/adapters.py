"""What differs between the ``depth-estimation`` models of ``transformers``: the prediction kind
each one gives and how its raw output becomes a frame-sized prediction. One adapter per family,
registered by the config's ``model_type``; :mod:`uavid3d.models.hf` runs them all the same way.

Every adapter brings the output back to the frame size with the protocol's resize
(:func:`uavid3d.metrics.resize_prediction`, bilinear), not with the bicubic of the processors'
own ``post_process_depth_estimation``, so a prediction is resized once, the way the benchmark
resizes. To add a family: subclass :class:`Adapter`, decorate it with
``@register_adapter("<model_type>", ...)``.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from ..errors import InputError
from ..metrics import resize_prediction

__all__ = ["Adapter", "ADAPTERS", "register_adapter", "adapter_for"]

log = logging.getLogger(__name__)
ADAPTERS: dict[str, type[Adapter]] = {}


def register_adapter(*model_types: str):
    """Class decorator: the adapter of configs whose ``model_type`` is one of ``model_types``."""

    def deco(cls):
        for t in model_types:
            ADAPTERS[t] = cls
        return cls

    return deco


class Adapter:
    """A model family. ``kind(config)`` is the kind its output has (None: unknown, the user must
    say); ``fp16`` whether it runs in half precision on CUDA; ``finish`` turns one raw output
    (h, w) into the (H, W) prediction of a frame of ``shape``."""

    fp16 = True

    def __init__(self, config, processor):
        self.config, self.processor = config, processor

    def kind(self) -> str | None:
        return None

    def check(self) -> None:
        """Refuse a processor set-up whose output geometry this adapter cannot undo."""

    def finish(self, raw: np.ndarray, shape, *, focal_px: float | None, extra: dict) -> np.ndarray:
        return resize_prediction(raw, shape)


@register_adapter("depth_anything", "dpt")
class RelativeDisparity(Adapter):
    """Depth Anything V1/V2 and DPT/MiDaS: affine-invariant disparity at the processed size
    (the 518-multiple, aspect-keeping resize of Depth Anything's processor). A Depth Anything
    checkpoint with ``depth_estimation_type: metric`` (the Metric-Indoor/Outdoor ones) gives
    metres."""

    def kind(self) -> str:
        if getattr(self.config, "depth_estimation_type", "relative") == "metric":
            return "metric-depth"
        return "relative-disparity"

    def check(self) -> None:
        if getattr(self.processor, "do_pad", False):
            raise InputError(f"{type(self.processor).__name__} pads images (do_pad=True); the "
                             "padding cannot be undone here: set do_pad false in "
                             "preprocessor_config.json")  # fmt: skip


@register_adapter("zoedepth")
class ZoeDepth(Adapter):
    """ZoeDepth: metres. Its processor reflect-pads the frame by ``int(sqrt(H / 2) * 3)`` rows
    (and the same of W) before resizing; the output is resized to the padded frame and the
    padding cut off, as transformers' own post-processing does."""

    fp16 = False  # the bin / attractor heads are not tested in half precision

    def kind(self) -> str:
        return "metric-depth"

    def finish(self, raw, shape, *, focal_px, extra) -> np.ndarray:
        H, W = shape
        if not getattr(self.processor, "do_pad", False):
            return resize_prediction(raw, shape)
        ph, pw = int(np.sqrt(H / 2) * 3), int(np.sqrt(W / 2) * 3)
        full = resize_prediction(raw, (H + 2 * ph, W + 2 * pw))
        return np.ascontiguousarray(full[ph : ph + H, pw : pw + W])


@register_adapter("depth_pro")
class DepthPro(Adapter):
    """Depth Pro: canonical inverse depth; metres = 1 / (inverse * W / f_px). The frame's own
    focal length is used where known (the paper's setting when intrinsics are given), else the
    one from the model's field-of-view head."""

    def kind(self) -> str:
        return "metric-depth"

    def finish(self, raw, shape, *, focal_px, extra) -> np.ndarray:
        H, W = shape
        if focal_px is None:
            fov = extra.get("field_of_view")
            if fov is None:
                raise InputError("Depth Pro needs the frame's focal length or a model with its "
                                 "field-of-view head (use_fov_model)")  # fmt: skip
            focal_px = 0.5 * W / math.tan(0.5 * math.radians(float(fov)))
        inv = resize_prediction(raw, shape) * np.float32(W / focal_px)
        return (1.0 / np.clip(inv, 1e-4, 1e4)).astype(np.float32)


def adapter_for(config, processor, kind: str | None) -> tuple[Adapter, str]:
    """The adapter of ``config.model_type`` (a plain resize for an unknown one) and the kind:
    the model's, or ``kind`` where the model does not say which (then it is required)."""
    cls = ADAPTERS.get(config.model_type, Adapter)
    adapter = cls(config, processor)
    adapter.check()
    known = adapter.kind()
    if known is None and kind is None:
        raise InputError(f"model type {config.model_type!r} has no adapter that knows its "
                         f"output kind; pass --kind (relative-disparity, relative-depth or "
                         f"metric-depth). Adapters: {sorted(ADAPTERS)}")  # fmt: skip
    if kind is not None and known is not None and kind != known:
        log.warning("warning: %s models give %s; using --kind %s as asked", config.model_type,
                    known, kind)  # fmt: skip
    return adapter, kind or known
