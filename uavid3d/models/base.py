"""The :class:`Predictor` protocol every depth model of ``uavid3d predict`` follows, and the
shared plumbing of the adapters: the ``models`` extra, device and precision choice, CPU threads.

A predictor turns RGB frames into predictions of one declared kind (``docs/conventions.md``,
"Predictions"): ``relative-disparity`` (MiDaS, Depth Anything), ``relative-depth`` or
``metric-depth`` (metres: ZoeDepth, Depth Pro, UniDepth). Any object with these attributes and
this ``predict`` method works; nothing has to subclass anything.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import InputError

__all__ = ["Predictor", "require_models_extra", "choose_device", "cpu_threads", "EXTRA_HINT"]

EXTRA_HINT = "pip install 'uavid3d[models]'  (torch, transformers, safetensors)"


@runtime_checkable
class Predictor(Protocol):
    """A depth model as ``uavid3d predict`` sees it.

    Attributes:
        kind: ``relative-disparity``, ``relative-depth`` or ``metric-depth``.
        model_id: what the submission names (a hub id, a folder name, ...).
        revision: which weights exactly (a hub commit, a content hash, a version string).
        device: where it runs (``cpu``, ``cuda``, ``cuda:1``, ...).
        precision: ``fp32``, ``fp16``, ``bf16``.
    """

    kind: str
    model_id: str
    revision: str
    device: str
    precision: str

    def predict(self, images: Sequence[np.ndarray],
                focal_px: Sequence[float | None] | None = None) -> list[np.ndarray]:  # fmt: skip
        """``images``: (H, W, 3) uint8 RGB frames; ``focal_px``: each frame's horizontal focal
        length in pixels at that size (None where unknown). Returns one (H, W) float32 array per
        frame, at the frame's own size."""
        ...


def require_models_extra():
    """``(torch, transformers)``, or an :class:`InputError` naming the extra to install."""
    try:
        import torch
        import transformers
    except ImportError as e:
        raise InputError(f"depth models need torch and transformers ({e}): {EXTRA_HINT}") from None
    return torch, transformers


def cpu_threads() -> int:
    """CPU cores this process may use (its affinity mask, else the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def choose_device(torch, device: str = "auto", *, fp16_ok: bool = True,
                  threads: int | None = None) -> tuple[str, str]:  # fmt: skip
    """``(device, precision)``: ``auto`` is CUDA when present, else the CPU. CUDA runs fp16
    where the model supports it (``fp16_ok``), the CPU fp32 with torch's thread count set to
    ``threads`` (default: :func:`cpu_threads`)."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise InputError(f"device {device!r} asked for, but torch sees no CUDA device "
                             f"(torch {torch.__version__}); use --device cpu or auto")  # fmt: skip
        return device, "fp16" if fp16_ok else "fp32"
    if device != "cpu":
        raise InputError(f"device must be auto, cpu or cuda[:N], got {device!r}")
    torch.set_num_threads(threads or cpu_threads())
    return "cpu", "fp32"
