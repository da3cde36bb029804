"""``uavid3d perf video``: the frames stage on a 4K video (UAVid's 4096x2160 at 20 fps), sampled
at 2 and 5 fps, next to a baseline measured in the same run: the plain OpenCV loop that decodes
every frame into an array (``read``), converts it to RGB and resizes / writes the sampled ones.

Each run is a child process (the stage through :func:`uavid3d.builder.frames.main`, local
executor), so its peak memory is its own: ``VmHWM`` read from ``/proc/self/status`` in the child
(a child's ``ru_maxrss`` keeps the parent's peak across fork + exec). Figures per sample rate:
decode ms per source frame (``grab``), ms per sampled frame, sampled frames/s, peak MiB, and
``ratio`` = baseline / stage wall time; ``identical_output`` compares the PNGs of both.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from ..builder.frames import TIMINGS_FILE
from .core import benchmark

__all__ = ["make_clip", "bench_video", "SIZE_4K"]

SIZE_4K = (4096, 2160)  # UAVid's videos (W x H)

# The stage, in a child: wall time around main() and the child's own peak memory.
_STAGE = """
import json, sys, time
from pathlib import Path
from uavid3d.builder import frames
from uavid3d.builder.recipe import parse_recipe
a = json.loads(sys.argv[1])
r = parse_recipe(a["recipe"], path=Path(a["dir"]) / "r.yaml", inputs=a["dir"])
t = time.perf_counter()
frames.main({}, r, Path(a["out"]))
wall = time.perf_counter() - t
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
print(json.dumps({"wall_s": wall, "peak_mb": hwm / 1024}))
"""

# The baseline, in a child: read() every frame, RGB, then the stage's own resize and PNG writer.
_BASELINE = """
import json, sys, time
from pathlib import Path
import cv2
from uavid3d.builder import frames
from uavid3d.builder.recipe import parse_recipe
a = json.loads(sys.argv[1])
r = parse_recipe(a["recipe"], path=Path(a["dir"]) / "r.yaml", inputs=a["dir"])
keep = {f["index"]: Path(a["out"]) / f["image"] for f in frames.plan_frames(r)}
(Path(a["out"]) / "images" / "v").mkdir(parents=True, exist_ok=True)
cap, i, dec = cv2.VideoCapture(str(Path(a["dir"]) / "clip.mp4")), 0, 0.0
t = time.perf_counter()
while True:
    t0 = time.perf_counter()
    ok, bgr = cap.read()
    dec += time.perf_counter() - t0
    if not ok:
        break
    if i in keep:
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        frames._write_png(keep[i], frames._process(rgb, None, tuple(a["out_hw"]), "area"), 3)
    i += 1
wall = time.perf_counter() - t
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
print(json.dumps({"wall_s": wall, "peak_mb": hwm / 1024, "read_ms_per_frame": dec * 1e3 / max(1, i)}))
"""


def make_clip(path: Path, frames: int = 60, size=SIZE_4K, fps: float = 20.0, seed: int = 0) -> Path:
    """A real encoded clip (MPEG-4 part 2, ``mp4v``): a blurred noise texture panning 8 px per
    frame with the frame number drawn in, so that the encoder has motion and detail to code."""
    import cv2

    w, h = size
    rng = np.random.default_rng(seed)
    base = cv2.resize(cv2.GaussianBlur(rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8), (3, 3), 0),
                      (w, h), interpolation=cv2.INTER_LINEAR)  # fmt: skip
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not vw.isOpened():
        raise RuntimeError(f"{path}: OpenCV cannot write mp4v video here")
    try:
        for i in range(frames):
            f = np.roll(base, 8 * i, axis=1)
            cv2.putText(f, f"{i:03d}", (w // 20, h // 3), cv2.FONT_HERSHEY_SIMPLEX, h / 100, (255, 255, 255), h // 50)
            vw.write(f)
    finally:
        vw.release()
    return path


def _child(code: str, args: dict) -> dict:
    r = subprocess.run([sys.executable, "-c", code, json.dumps(args)], capture_output=True, text=True)
    if r.returncode:
        raise RuntimeError(f"perf video child failed: {r.stderr.strip().splitlines()[-1:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _recipe(sample_fps: float) -> dict:
    return {"scene": "perf", "location": {"crs": "EPSG:25832", "vertical_datum": "DHHN2016", "global_shift": [0, 0, 0]},
            "sequences": [{"name": "v", "video": "clip.mp4"}], "georef": {"preset": "none"},
            "frames": {"size": [512, 1024], "sample_fps": sample_fps}}  # fmt: skip


def _same_pngs(a: Path, b: Path) -> bool:
    fa = sorted(p.relative_to(a) for p in (a / "images").rglob("*.png"))
    fb = sorted(p.relative_to(b) for p in (b / "images").rglob("*.png"))
    return bool(fa) and fa == fb and all((a / p).read_bytes() == (b / p).read_bytes() for p in fa)


def bench_video(runs: int = 1, *, frames: int = 60, rates=(2.0, 5.0)) -> dict:
    """Figures of the stage and the baseline at each sample rate (medians of ``runs``)."""
    res: dict = {"clip": f"{SIZE_4K[0]}x{SIZE_4K[1]} mp4v, {frames} frames at 20 fps", "output": "540x1024"}
    with tempfile.TemporaryDirectory(prefix="uavid3d-perf-video-") as tmp:
        tmp = Path(tmp)
        make_clip(tmp / "clip.mp4", frames)
        for sfps in rates:
            p = f"{sfps:g}fps_"
            stage, base = [], []
            for k in range(runs):
                args = {"recipe": _recipe(sfps), "dir": str(tmp), "out_hw": [540, 1024]}
                stage.append(_child(_STAGE, {**args, "out": str(tmp / f"stage{sfps}_{k}")}))
                base.append(_child(_BASELINE, {**args, "out": str(tmp / f"base{sfps}_{k}")}))
            ts = [json.loads((tmp / f"stage{sfps}_{k}" / TIMINGS_FILE).read_text())["videos"][0] for k in range(runs)]
            t = {key: float(np.median([x[key] for x in ts])) for key in ts[0] if key.endswith("ms_per_frame")
                 or key.endswith("ms_per_sample")} | {"sampled": ts[0]["sampled"]}  # fmt: skip
            wall = float(np.median([s["wall_s"] for s in stage]))
            bwall = float(np.median([b["wall_s"] for b in base]))
            res.update({
                f"{p}sampled": t["sampled"],
                f"{p}decode_ms_per_frame": round(t["grab_ms_per_frame"], 3),
                f"{p}ms_per_sample": round(sum(t[f"{s}_ms_per_sample"] for s in ("retrieve", "process", "write")), 1),
                f"{p}sampled_frames_per_s": round(t["sampled"] / wall, 2),
                f"{p}peak_mb": round(max(s["peak_mb"] for s in stage), 1),
                f"{p}stage_s": round(wall, 3),
                f"{p}baseline_read_ms_per_frame": round(float(np.median([b["read_ms_per_frame"] for b in base])), 3),
                f"{p}baseline_s": round(bwall, 3),
                f"{p}baseline_peak_mb": round(max(b["peak_mb"] for b in base), 1),
                f"{p}ratio": round(bwall / wall, 2),
                f"{p}identical_output": _same_pngs(tmp / f"stage{sfps}_0", tmp / f"base{sfps}_0"),
            })  # fmt: skip
    return res


@benchmark("video")
def _bench(repeat: int) -> dict:
    return bench_video(max(1, min(3, repeat // 10)))
