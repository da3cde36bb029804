#!/usr/bin/env bash
# Dense stage of flat-urban with both back-ends on a CUDA machine: PatchMatch (pycolmap-cuda12)
# and the CPU plane sweep, same workspace, same fusion and label steps; prints AbsRel, coverage,
# per-frame time and the LiDAR roof distances of each. Usage:
#   bash scripts/mvs_cuda_check.sh [OUT_DIR]        (default /tmp/mvs-cuda-check)
# Needs pycolmap with CUDA (`pip install pycolmap-cuda12`, the package's `cuda` extra, in place
# of the CPU `pycolmap`). Exits 3 when pycolmap has no CUDA, so a CPU machine says so.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-/tmp/mvs-cuda-check}"
mkdir -p "$OUT"
python3 - <<'PY'
import sys
import pycolmap
print(f"pycolmap {pycolmap.__version__}, has_cuda={pycolmap.has_cuda}")
from uavid3d.mvs.stage import CONFS, resolve_conf
print("backend: auto picks", resolve_conf(CONFS["auto"])["backend"])
if not pycolmap.has_cuda:
    print("no CUDA in this pycolmap: install pycolmap-cuda12 on a CUDA machine to run PatchMatch")
    sys.exit(3)
PY
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
# 30 frames per sequence at 512x1024; seq1 is the forward flight over area a.
python3 -m uavid3d check mvs --preset flat-urban --sequence seq1 --frames-per-sequence 30 \
    --out "$OUT" --backends cuda-patchmatch cpu-planesweep
echo "figures: $OUT/figures.json"
