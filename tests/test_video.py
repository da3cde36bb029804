"""4K video in bounded memory (issue 17): a recipe's ``video:`` sequence, a real mp4v clip at
UAVid's 4096x2160 and 20 fps written here, sampled by the frames stage at 2 and 5 fps in a child
process whose own peak memory (VmHWM) must stay under 1.5 GB -- less than the decoded clip
(70 frames x 26.5 MB = 1.86 GB), so a stage that held the clip could not pass. The sampled
indices follow from the clip's 20 fps alone, each sampled frame is the source frame at its index
decoded and resized here, and the per-frame decode times are recorded without becoming outputs."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from uavid3d import records
from uavid3d.builder import frames as frames_stage
from uavid3d.builder.recipe import parse_recipe

W, H, FPS, N = 4096, 2160, 20.0, 70  # 3.5 s of UAVid-sized video
LIMIT_KB = 1.5e9 / 1024

CHILD = """
import json, sys
from pathlib import Path
from uavid3d.builder import frames
from uavid3d.builder.recipe import parse_recipe
a = json.loads(sys.argv[1])
frames.main({}, parse_recipe(a["recipe"], path=Path(a["dir"]) / "r.yaml", inputs=a["dir"]), Path(a["out"]))
print(next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")))
"""


def recipe_dict(sample_fps):
    return {"scene": "t", "location": {"crs": "EPSG:25832", "vertical_datum": "DHHN2016", "global_shift": [0, 0, 0]},
            "sequences": [{"name": "v", "video": "clip.mp4"}], "georef": {"preset": "none"},
            "frames": {"size": [512, 1024], "sample_fps": sample_fps}}  # fmt: skip


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """A textured 4K clip panning 8 px per frame (every frame differs from its neighbours)."""
    d = tmp_path_factory.mktemp("video")
    rng = np.random.default_rng(0)
    base = cv2.resize(cv2.GaussianBlur(rng.integers(0, 255, (H // 8, W // 8, 3), dtype=np.uint8), (3, 3), 0),
                      (W, H), interpolation=cv2.INTER_LINEAR)  # fmt: skip
    vw = cv2.VideoWriter(str(d / "clip.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (W, H))
    assert vw.isOpened()
    for i in range(N):
        f = np.roll(base, 8 * i, axis=1)
        cv2.putText(f, f"{i:03d}", (200, 700), cv2.FONT_HERSHEY_SIMPLEX, 20, (255, 255, 255), 40)
        vw.write(f)
    vw.release()
    return d


def decoded(path, indices):
    """The clip's frames at ``indices``, decoded here with plain sequential reads."""
    cap, out, i = cv2.VideoCapture(str(path)), {}, 0
    while i <= max(indices):
        ok, bgr = cap.read()
        assert ok
        if i in indices:
            out[i] = bgr
        i += 1
    cap.release()
    return out


@pytest.mark.parametrize("sample_fps", [2.0, 5.0])
def test_4k_video_is_sampled_in_bounded_memory(clip, tmp_path, sample_fps):
    out = tmp_path / "frames"
    args = {"recipe": recipe_dict(sample_fps), "dir": str(clip), "out": str(out)}
    r = subprocess.run([sys.executable, "-c", CHILD, json.dumps(args)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    peak_kb = int(r.stdout.split()[-1])
    assert N * W * H * 3 / 1024 > LIMIT_KB > peak_kb, f"peak {peak_kb / 1024:.0f} MiB"

    info = frames_stage.read_frames_json(out)
    step = int(FPS / sample_fps)  # 10 and 4 source frames per sample
    want = list(range(0, N, step))  # the last tick that still lies inside 3.5 s of video
    assert [f["index"] for f in info["frames"]] == want
    assert [f["time_s"] for f in info["frames"]] == pytest.approx([i / FPS for i in want])
    seq = info["sequences"]["v"]
    assert seq["source_fps"] == pytest.approx(FPS) and seq["source_size"] == [W, H]
    assert seq["image_size"] == [540, 1024]  # self-calibrating: width 1024, 4096x2160's aspect

    # A sampled frame is the source frame at its index, resized as the stage says (area).
    k = want[len(want) // 2]
    src = decoded(clip / "clip.mp4", {k - 1, k, k + 1})
    got = cv2.imread(str(out / f"images/v/v_{k:06d}.png"))
    resized = {i: cv2.resize(src[i], (1024, 540), interpolation=cv2.INTER_AREA) for i in src}
    assert np.array_equal(got, resized[k])
    assert not np.array_equal(got, resized[k - 1]) and not np.array_equal(got, resized[k + 1])

    # Decode times per frame, in a file the stage's digest leaves out.
    t = json.loads((out / frames_stage.TIMINGS_FILE).read_text())["videos"]
    assert len(t) == 1 and t[0]["sequence"] == "v"
    assert t[0]["decoded"] == want[-1] + 1 and t[0]["sampled"] == len(want)
    assert sorted(t[0]["decode_ms"]) == [f["frame_id"] for f in info["frames"]]
    assert all(ms > 0 for ms in t[0]["decode_ms"].values()) and t[0]["grab_ms_per_frame"] > 0
    assert 0 < t[0]["peak_rss_mb"] * 1024 <= peak_kb + 52  # the task's peak, to 0.1 MiB
    assert frames_stage.TIMINGS_FILE not in records.output_files(out)


def test_video_outputs_are_byte_identical_between_runs(clip, tmp_path):
    """Two runs (new timings each time) give the same outputs and the same digest."""
    r = parse_recipe(recipe_dict(2.0), path=clip / "r.yaml", inputs=clip)
    a, b = tmp_path / "a", tmp_path / "b"
    frames_stage.main({}, r, a)
    frames_stage.main({}, r, b)
    fa, fb = records.output_files(a), records.output_files(b)
    assert fa == fb and "frames.json" in fa and len(fa) == 1 + N // 10
    assert (a / frames_stage.TIMINGS_FILE).read_bytes() != (b / frames_stage.TIMINGS_FILE).read_bytes()
