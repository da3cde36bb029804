"""Depth-model adapters for ``uavid3d predict`` (layer 3; imports core only).

* :class:`Predictor`: the protocol any model follows (``kind``, ``model_id``, ``revision``,
  ``device``, ``precision`` and ``predict(images, focal_px) -> list of (H, W) float32``);
* :func:`load_predictor`: a ``transformers`` ``depth-estimation`` checkpoint from a local folder
  or the local Hugging Face cache (:mod:`uavid3d.models.hf`), with one adapter per model family
  (:mod:`uavid3d.models.adapters`, registered by ``model_type``).

torch and transformers are the ``models`` extra (``pip install 'uavid3d[models]'``), imported
only when a model is loaded.
"""

from __future__ import annotations

from .adapters import ADAPTERS, Adapter, register_adapter
from .base import EXTRA_HINT, Predictor, choose_device, cpu_threads, require_models_extra

__all__ = ["Predictor", "load_predictor", "ADAPTERS", "Adapter", "register_adapter",
           "EXTRA_HINT", "choose_device", "cpu_threads", "require_models_extra"]  # fmt: skip


def load_predictor(model: str, *, device: str = "auto", kind: str | None = None,
                   threads: int | None = None) -> Predictor:  # fmt: skip
    """The predictor of ``model``: a folder or hub id of a ``transformers`` depth-estimation
    checkpoint (see :func:`uavid3d.models.hf.load_hf_predictor`)."""
    from .hf import load_hf_predictor

    return load_hf_predictor(model, device=device, kind=kind, threads=threads)
