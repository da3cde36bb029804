"""``uavid3d perf predict``: frames/s of ``uavid3d predict``'s model path on the CPU, with a tiny
randomly initialised Depth-Anything-style model (Depth Anything V2's own processor settings:
518-multiple resize), its time split into preprocessing, model and postprocessing; next to it
the same model through ``transformers.pipeline("depth-estimation")`` frame by frame (the
baseline: ``ratio`` = ours / pipeline frames/s). Unavailable (and said so) without the
``models`` extra. Threads: one (``uavid3d perf`` figures are per core)."""

from __future__ import annotations

import tempfile
import time

import numpy as np

from .core import benchmark

__all__ = ["tiny_depth_anything", "bench_predict"]

# Depth Anything V2's preprocessor_config.json (depth-anything/Depth-Anything-V2-Small-hf).
DA_V2_PROCESSOR = dict(do_resize=True, size={"height": 518, "width": 518}, keep_aspect_ratio=True,
                       ensure_multiple_of=14, resample=3, do_rescale=True,
                       rescale_factor=1 / 255, do_normalize=True, image_mean=[0.485, 0.456, 0.406],
                       image_std=[0.229, 0.224, 0.225], do_pad=False)  # fmt: skip


def tiny_depth_anything(folder, *, seed: int = 0, hidden: int = 32) -> str:
    """Save a tiny random Depth Anything model (a 4-layer Dinov2 backbone) and Depth Anything
    V2's image processor into ``folder``; returns the folder."""
    import torch
    from transformers import (
        DepthAnythingConfig,
        DepthAnythingForDepthEstimation,
        Dinov2Config,
        DPTImageProcessor,
    )

    torch.manual_seed(seed)
    backbone = Dinov2Config(hidden_size=hidden, num_hidden_layers=4, num_attention_heads=2,
                            intermediate_size=2 * hidden, patch_size=14, image_size=518,
                            out_features=["stage1", "stage2", "stage3", "stage4"],
                            reshape_hidden_states=False)  # fmt: skip
    cfg = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=hidden,
                              neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
                              head_hidden_size=8, patch_size=14)  # fmt: skip
    DepthAnythingForDepthEstimation(cfg).eval().save_pretrained(folder)
    DPTImageProcessor(**DA_V2_PROCESSOR).save_pretrained(folder)
    return str(folder)


def _frames(n: int, size) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (*size, 3), dtype=np.uint8) for _ in range(n)]


def bench_predict(repeat: int = 3, *, frames: int = 8, size=(512, 1024), batch: int = 4) -> dict:
    """Figures of the tiny model on ``frames`` frames of ``size`` (median of ``repeat`` runs)."""
    try:
        import torch
        import transformers
    except ImportError as e:
        return {"available": False, "reason": f"{e}; pip install 'uavid3d[models]'"}
    from ..models import load_predictor

    torch.set_num_threads(1)
    imgs = _frames(frames, size)
    with tempfile.TemporaryDirectory(prefix="uavid3d-perf-predict-") as tmp:
        pred = load_predictor(tiny_depth_anything(tmp), device="cpu", threads=1)
        pred.predict(imgs[:batch], [None] * batch)  # warm-up
        runs = []
        for _ in range(max(1, repeat)):
            pred.timings = dict.fromkeys(pred.timings, 0.0)
            t0 = time.perf_counter()
            for i in range(0, frames, batch):
                pred.predict(imgs[i : i + batch], [None] * len(imgs[i : i + batch]))
            runs.append((time.perf_counter() - t0, dict(pred.timings)))
        wall, parts = sorted(runs, key=lambda r: r[0])[len(runs) // 2]
        pipe = transformers.pipeline("depth-estimation", model=tmp, device="cpu")
        from PIL import Image

        pil = [Image.fromarray(a) for a in imgs]
        pipe(pil[0])
        t0 = time.perf_counter()
        for im in pil:
            pipe(im)
        pipe_s = time.perf_counter() - t0
        shape = pred.preprocess(imgs[:1]).shape
    fps = frames / wall
    return {
        "available": True,
        "model": "tiny random Depth Anything (Dinov2 4x32), V2 processor",
        "frames": frames,
        "image": f"{size[0]}x{size[1]}",
        "model_input": f"{shape[-2]}x{shape[-1]}",
        "batch": batch,
        "frames_per_s": round(fps, 2),
        "preprocess_ms_per_frame": round(parts["preprocess"] / frames * 1e3, 1),
        "model_ms_per_frame": round(parts["model"] / frames * 1e3, 1),
        "postprocess_ms_per_frame": round(parts["postprocess"] / frames * 1e3, 1),
        "pipeline_frames_per_s": round(frames / pipe_s, 2),
        "ratio": round(fps / (frames / pipe_s), 2),
    }


@benchmark("predict")
def _bench(repeat: int) -> dict:
    return bench_predict(max(1, min(3, repeat // 10)))
