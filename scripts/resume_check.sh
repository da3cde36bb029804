#!/usr/bin/env bash
# Exact resume on a flat-urban build: an uninterrupted build, then the same build SIGKILLed (its
# whole process group) at 20/40/60/80 % of the uninterrupted build's time and restarted; each
# resumed MANIFEST must equal the uninterrupted one. Prints one line per kill and exits 1 when
# any MANIFEST differs.
#
#   scripts/resume_check.sh [OUT]          (default OUT: work/resume-check)
#
# Environment: SEED (0), FRAMES (12), SIZE (384x768), SCENE (flat-urban-a), FRACTIONS
# ("20 40 60 80"), BUILD_ARGS (extra `uavid3d build` options), UAVID3D (the command, default
# "python3 -m uavid3d.cli"). On the shared 2-core machine a 12-frame flat-urban-a build takes
# about 4 minutes, the whole check about 20; run it with `nice -n 10`.
set -euo pipefail

OUT=${1:-work/resume-check}
SEED=${SEED:-0}
FRAMES=${FRAMES:-12}
SIZE=${SIZE:-384x768}
SCENE=${SCENE:-flat-urban-a}
FRACTIONS=${FRACTIONS:-"20 40 60 80"}
BUILD_ARGS=${BUILD_ARGS:-}
UAVID3D=${UAVID3D:-"python3 -m uavid3d.cli"}
RECIPE="$(cd "$(dirname "$0")/.." && pwd)/recipes/synthetic/flat-urban.yaml"

mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
world="$OUT/world-s$SEED-f$FRAMES-$SIZE"
if [ ! -f "$world/world.json" ]; then
    $UAVID3D synth flat-urban --out "$world" --frames "$FRAMES" --size "$SIZE" --seed "$SEED" --no-progress
fi

now() { date +%s.%N; }
# shellcheck disable=SC2086  # UAVID3D and BUILD_ARGS are word lists
build_cmd() { echo $UAVID3D build "$RECIPE" --inputs "$world" --workdir "$1" --scene "$SCENE" $BUILD_ARGS; }

rm -rf "$OUT/ref"
t0=$(now)
$(build_cmd "$OUT/ref") > "$OUT/ref.log" 2>&1 || { echo "uninterrupted build failed: $OUT/ref.log"; tail -5 "$OUT/ref.log"; exit 1; }
T=$(echo "$(now) - $t0" | bc)
ref="$OUT/ref/dataset/$SCENE/MANIFEST.json"
printf 'uninterrupted build of %s (seed %s, %s frames, %s): %.0f s\n' "$SCENE" "$SEED" "$FRAMES" "$SIZE" "$T"

failed=0
for f in $FRACTIONS; do
    wd="$OUT/kill$f"
    rm -rf "$wd"
    delay=$(echo "$T * $f / 100" | bc -l)
    # Its own session, so that the kill reaches every process of the build (pool workers too).
    setsid $(build_cmd "$wd") > "$wd.killed.log" 2>&1 &
    pid=$!
    sleep "$delay"
    if kill -0 "$pid" 2> /dev/null; then
        kill -KILL -- "-$pid" 2> /dev/null || true
        killed="killed after $(printf '%.0f' "$delay") s"
    else
        killed="finished before the kill at $(printf '%.0f' "$delay") s"
    fi
    wait "$pid" 2> /dev/null || true
    where=$(tail -n 1 "$wd/build/$SCENE/logs/build.log" 2> /dev/null | cut -c21- || true)
    t1=$(now)
    $(build_cmd "$wd") > "$wd.resume.log" 2>&1 || { echo "$f %: resumed build failed: $wd.resume.log"; failed=1; continue; }
    t_resume=$(echo "$(now) - $t1" | bc)
    verdict=$(python3 - "$ref" "$wd/dataset/$SCENE/MANIFEST.json" << 'EOF'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
bad = sorted(k for k in set(a["files"]) | set(b["files"]) if a["files"].get(k) != b["files"].get(k))
other = sorted(k for k in set(a) | set(b) if k != "files" and a.get(k) != b.get(k))
if not bad and not other:
    print("MANIFEST identical")
else:
    print(f"MANIFEST DIFFERS: {len(bad)} of {len(a['files'])} files ({', '.join(bad[:5])}{' ...' if len(bad) > 5 else ''})"
          + (f", fields {other}" if other else ""))
EOF
)
    case "$verdict" in "MANIFEST identical") ;; *) failed=1 ;; esac
    printf '%s %%: %s (last build.log line: %s); resumed in %.0f s: %s\n' "$f" "$killed" "$where" "$t_resume" "$verdict"
done
exit $failed
