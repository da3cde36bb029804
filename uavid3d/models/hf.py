"""The Hugging Face ``transformers`` adapter: any ``depth-estimation`` checkpoint
(``AutoImageProcessor`` + ``AutoModelForDepthEstimation``: Depth Anything V1/V2, DPT/MiDaS,
ZoeDepth, Depth Pro, ...) as a :class:`uavid3d.models.Predictor`.

Weights come from a local folder or the local Hugging Face cache only; nothing is downloaded
(``local_files_only=True``). Preprocessing is the checkpoint's own processor (for Depth
Anything its 518-multiple, aspect-keeping resize: the model's default inference set-up); a batch
runs in one forward pass; the raw output goes through the family's adapter
(:mod:`uavid3d.models.adapters`), which resizes it to the frame with the protocol's resize.
torch and transformers are imported inside the functions (the ``models`` extra).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import InputError
from .adapters import adapter_for
from .base import choose_device, require_models_extra

__all__ = ["HFDepthPredictor", "load_hf_predictor", "resolve_model"]

log = logging.getLogger(__name__)

_WEIGHTS = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin",
            "pytorch_model.bin.index.json")  # fmt: skip


def _how_to_get(model: str) -> str:
    return (f"download it first on a machine with internet access, e.g. `hf download {model}` "
            f"(older huggingface_hub: `huggingface-cli download {model}`), then copy the "
            f"Hugging Face cache (~/.cache/huggingface/hub, or $HF_HOME) here or pass the "
            f"downloaded folder as --model; nothing is downloaded by uavid3d predict")  # fmt: skip


def resolve_model(model: str) -> tuple[Path, str, str]:
    """``(folder, model_id, revision)`` of ``model``: a local folder (revision: a content hash of
    its weight files) or a hub id found in the local cache (revision: the cached commit)."""
    p = Path(model).expanduser()
    if p.is_dir():
        return _check_folder(p, model), p.resolve().name, "sha256:" + _weights_hash(p)
    if p.exists() or model.startswith((".", "/", "~")):
        raise InputError(f"{model}: not a model folder (no such directory)")
    try:
        from huggingface_hub import snapshot_download
        from huggingface_hub.errors import HFValidationError, LocalEntryNotFoundError
    except ImportError as e:
        raise InputError(f"huggingface_hub missing ({e}); pip install 'uavid3d[models]'") from None
    try:
        folder = Path(snapshot_download(model, local_files_only=True))
    except (LocalEntryNotFoundError, FileNotFoundError, OSError) as e:
        raise InputError(f"{model}: not a local folder and not in the local Hugging Face cache "
                         f"({type(e).__name__}); {_how_to_get(model)}") from None  # fmt: skip
    except HFValidationError:
        raise InputError(f"{model}: neither a folder nor a hub id (owner/name)") from None
    return _check_folder(folder, model), model, folder.name


def _check_folder(folder: Path, model: str) -> Path:
    if not (folder / "config.json").exists():
        raise InputError(f"{folder}: no config.json, so not a transformers model folder; "
                         f"{_how_to_get(model)}")  # fmt: skip
    if not any((folder / w).exists() for w in _WEIGHTS):
        raise InputError(f"{folder}: no weights ({' / '.join(_WEIGHTS[::2])}); "
                         f"{_how_to_get(model)}")  # fmt: skip
    if not (folder / "preprocessor_config.json").exists():
        raise InputError(f"{folder}: no preprocessor_config.json (save the image processor "
                         f"with the model: processor.save_pretrained(folder))")  # fmt: skip
    return folder


def _weights_hash(folder: Path) -> str:
    import hashlib

    from ..store import sha256_file

    h = hashlib.sha256()
    for f in sorted(folder.glob("*")):
        if f.is_file() and (f.suffix in (".safetensors", ".bin") or f.name == "config.json"):
            h.update(f"{f.name}:{sha256_file(f)}\n".encode())
    return h.hexdigest()[:16]


class HFDepthPredictor:
    """A ``transformers`` depth model with its processor and adapter (see the module docstring).
    ``timings`` adds up seconds spent in ``preprocess``, ``model`` and ``postprocess``."""

    def __init__(self, model, processor, adapter, *, kind: str, model_id: str, revision: str,
                 device: str, precision: str):  # fmt: skip
        self.model, self.processor, self.adapter = model, processor, adapter
        self.kind, self.model_id, self.revision = kind, model_id, revision
        self.device, self.precision = device, precision
        self.timings = {"preprocess": 0.0, "model": 0.0, "postprocess": 0.0}

    def preprocess(self, images: Sequence[np.ndarray]):
        """The processor's pixel values of a batch, on the device in the model's precision."""
        import torch

        t0 = time.perf_counter()
        sizes = {im.shape for im in images}
        if len(sizes) != 1 or len(next(iter(sizes))) != 3 or next(iter(sizes))[2] != 3:
            raise InputError(f"a batch needs (H, W, 3) RGB frames of one size, got {sorted(sizes)}")
        pv = self.processor(images=list(images), return_tensors="pt")["pixel_values"]
        dtype = torch.float16 if self.precision == "fp16" else torch.float32
        pv = pv.to(self.device, dtype=dtype)
        self.timings["preprocess"] += time.perf_counter() - t0
        return pv

    def forward(self, pixel_values) -> tuple[np.ndarray, list[dict]]:
        """Raw outputs (B, h, w) float32 on the host, and per-frame extras (field of view)."""
        import torch

        t0 = time.perf_counter()
        with torch.inference_mode():
            out = self.model(pixel_values=pixel_values)
        raw = out.predicted_depth.float().cpu().numpy()
        fov = getattr(out, "field_of_view", None)
        fovs = fov.float().cpu().numpy().reshape(-1).tolist() if fov is not None else [None] * len(raw)
        self.timings["model"] += time.perf_counter() - t0  # .cpu() waited for the device
        return raw, [{"field_of_view": f} for f in fovs]

    def postprocess(self, raw, extras, shape, focal_px) -> list[np.ndarray]:
        t0 = time.perf_counter()
        outs = [self.adapter.finish(np.ascontiguousarray(r, dtype=np.float32), shape,
                                    focal_px=f, extra=e).astype(np.float32, copy=False)
                for r, e, f in zip(raw, extras, focal_px, strict=True)]  # fmt: skip
        self.timings["postprocess"] += time.perf_counter() - t0
        return outs

    def predict(self, images: Sequence[np.ndarray],
                focal_px: Sequence[float | None] | None = None) -> list[np.ndarray]:  # fmt: skip
        if not len(images):
            return []
        focal_px = list(focal_px) if focal_px is not None else [None] * len(images)
        raw, extras = self.forward(self.preprocess(images))
        return self.postprocess(raw, extras, images[0].shape[:2], focal_px)


def load_hf_predictor(model: str, *, device: str = "auto", kind: str | None = None,
                      threads: int | None = None) -> HFDepthPredictor:  # fmt: skip
    """A :class:`HFDepthPredictor` of ``model`` (a folder or a cached hub id), on ``device``
    (``auto``: CUDA in fp16 where the family allows it, else the CPU with ``threads`` threads).
    ``kind`` is needed only for a model type without an adapter that knows its kind."""
    torch, transformers = require_models_extra()
    folder, model_id, revision = resolve_model(model)
    try:
        config = transformers.AutoConfig.from_pretrained(folder, local_files_only=True)
        processor = transformers.AutoImageProcessor.from_pretrained(folder, local_files_only=True)
    except (OSError, ValueError, KeyError) as e:
        raise InputError(f"{folder}: cannot read the model config or image processor "
                         f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    adapter, kind = adapter_for(config, processor, kind)
    dev, precision = choose_device(torch, device, fp16_ok=adapter.fp16, threads=threads)
    try:
        net = transformers.AutoModelForDepthEstimation.from_pretrained(folder, local_files_only=True)
    except (OSError, ValueError) as e:
        raise InputError(f"{folder}: cannot load the weights as a depth-estimation model "
                         f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    net = net.to(dev, dtype=torch.float16 if precision == "fp16" else torch.float32).eval()
    log.info("model %s (%s, revision %s): %s on %s, %s", model_id, config.model_type, revision,
             kind, dev, precision)  # fmt: skip
    return HFDepthPredictor(net, processor, adapter, kind=kind, model_id=model_id,
                            revision=revision, device=dev, precision=precision)  # fmt: skip
