#!/usr/bin/env bash
# The main job on the built-in default, resumable stage by stage:
#   collect 50 easy-pick demos -> train the tiny geosem preset -> evaluate in closed loop -> probe.
# Each stage is skipped when its output is complete; an interrupted training run resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl}
GEOSEM=${GEOSEM:-.venv/bin/geosem}
OUT=${OUT:-outputs/demo}
EPISODES=${EPISODES:-50}
EVAL_EPISODES=${EVAL_EPISODES:-20}
WORKERS=${WORKERS:-2}
mkdir -p "$OUT"

data="$OUT/easy-pick.hdf5"
if [ ! -f "$data" ]; then
    "$GEOSEM" collect easy-pick --episodes "$EPISODES" --workers "$WORKERS" --seed 0 --out "$data"
fi

run="$OUT/run-geosem"
if [ -f "$run/config.json" ]; then
    "$GEOSEM" train "$data" --out "$run" --resume
else
    "$GEOSEM" train "$data" --variant geosem --preset tiny --seed 0 --out "$run"
fi

"$GEOSEM" eval "$run" --task easy-pick --scene base,b1,b2,d --episodes "$EVAL_EPISODES" \
    --workers "$WORKERS" --threads 1 --seed 0 --out "$OUT/eval"

"$GEOSEM" probe "$run" --data "$data" --out "$OUT/probe"
echo "demo outputs in $OUT"
