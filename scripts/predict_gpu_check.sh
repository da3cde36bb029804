#!/usr/bin/env bash
# GPU check of `uavid3d predict` (issue 16): the tiny random Depth Anything model of
# `uavid3d perf predict` on a small fake dataset at 512x1024, once on CUDA (fp16) and once on the
# CPU (fp32); prints frames/s of each and the max abs difference of the outputs relative to the
# CPU output's range, which must be within fp16 tolerance (< 1e-2). Needs torch with CUDA and
# transformers. Writes into ${OUT:-/tmp/predict-gpu-check}.
set -euo pipefail
OUT=${OUT:-/tmp/predict-gpu-check}
mkdir -p "$OUT"
python3 - "$OUT" <<'PY'
import json, sys, time
from pathlib import Path
import numpy as np
from uavid3d.bench.predict import predict
from uavid3d.data.fake import make_fake_dataset
from uavid3d.perf.models import tiny_depth_anything

out = Path(sys.argv[1])
gt = make_fake_dataset(out / "gt", scenes=("gpu",), frames_per_sequence=16, size=(512, 1024),
                       sparse_every=0, seed=0)
model = tiny_depth_anything(out / "tiny-da")
res = {}
for dev in ("cuda", "cpu"):
    s = predict(gt, "all", model, out / f"sub-{dev}", device=dev, batch_size=8, progress=False,
                scaling=["reference-lsq"])
    res[dev] = s.to_json()
diffs = []
for f in sorted((out / "sub-cpu" / "gpu").glob("*.npy")):
    a, b = np.load(f), np.load(out / "sub-cuda" / "gpu" / f.name)
    diffs.append(float(np.abs(a - b).max() / max(np.ptp(a), 1e-12)))
res["max_rel_abs_diff"] = max(diffs)
res["ok"] = res["cuda"]["precision"] == "fp16" and max(diffs) < 1e-2
print(json.dumps(res, indent=2))
(out / "result.json").write_text(json.dumps(res, indent=2))
sys.exit(0 if res["ok"] else 1)
PY
