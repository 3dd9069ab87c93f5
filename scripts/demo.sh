#!/usr/bin/env bash
# The main job on the built-in default, resumable stage by stage:
#   collect 200 easy-pick demos at 64 px -> train tiny geosem with the `rays` recipe (stage 1,
#   then 3200 steps with the waypoint-relative pixel pathway and its triangulated grasp point,
#   model/training/recipes.py;
#   docs/history.md) -> probe -> evaluate in closed loop,
#   printing the success table last.
# Each stage is skipped when its output is complete; an interrupted training run resumes.
# Measured on 2 cores (docs/results.md, "Scene shifts"): the `rays` recipe's 3200 steps (205k samples)
# in 41.1 min with stage 1 reused (a test suite ran beside it for 10 min); easy-pick base 48/50 =
# 96% [87, 99], raised table (d) 42/50 = 84% [71, 92]. RECIPE=pathway: 35.2 min, base 94%, d 40%.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl}
GEOSEM=${GEOSEM:-.venv/bin/geosem}
OUT=${OUT:-outputs/demo}
EPISODES=${EPISODES:-200}
EVAL_EPISODES=${EVAL_EPISODES:-50}
STEPS=${STEPS:-}  # WAM steps; empty keeps the recipe's 3200
RECIPE=${RECIPE:-rays}  # model/training/recipes.py
WORKERS=${WORKERS:-2}
# more `geosem train` overrides, space-separated, e.g. TRAIN_SET=train.compile=true (the compiled
# blocks: 31.6 min to the same 90%, docs/training.md)
read -r -a train_set <<< "${TRAIN_SET:-}"
steps=()
if [ -n "$STEPS" ]; then steps=(--steps "$STEPS"); fi
mkdir -p "$OUT"

data="$OUT/easy-pick.hdf5"
if [ ! -f "$data" ]; then
    "$GEOSEM" collect easy-pick --episodes "$EPISODES" --workers "$WORKERS" --seed 0 --resolution 64 --out "$data"
fi

run="$OUT/run-geosem"
if [ -f "$run/config.json" ]; then
    "$GEOSEM" train "$data" --out "$run" --resume
else
    "$GEOSEM" train "$data" --variant geosem --preset tiny --recipe "$RECIPE" --seed 0 "${steps[@]}" --out "$run" \
        "${train_set[@]}"
fi

"$GEOSEM" probe "$run" --data "$data" --out "$OUT/probe"

"$GEOSEM" eval "$run" --task easy-pick --scene base,b1,b2,d --episodes "$EVAL_EPISODES" \
    --workers "$WORKERS" --threads 1 --seed 0 --out "$OUT/eval"
echo "demo outputs in $OUT"
