#!/usr/bin/env bash
# The main job on the built-in default, resumable stage by stage:
#   collect 200 easy-pick demos at 64 px -> train tiny geosem with the `robust-sharp` recipe
#   (stage 1, then 2600 steps with the pixel pathway on ImageNet EfficientNet-Lite0's first stages,
#   its grasp point triangulated, a random-background copy of each batch beside it, half of those
#   backgrounds sharp two-colour cells, and the experts reading the TCP's height above the
#   predicted point; model/training/recipes.py, docs/history.md) -> probe -> evaluate in closed
#   loop, printing the success table last.
# Each stage is skipped when its output is complete; an interrupted training run resumes.
# Measured on 2 cores (docs/results.md, "Scene shifts"): the recipe's 2600 steps (166k samples) in
# 65.5 min with stage 1 (tests beside it for about 15 min); easy-pick base 49/50 = 98% [90, 100],
# b1 29/50 = 58% [44, 71], b2 18/50 = 36% [24, 50], d 45/50 = 90% [79, 96] (training seed 1:
# 96%, 84%, 50%, 82%).
# RECIPE=robust-height (the same without the sharp backgrounds): base 98%, b1 54%, b2 2%, d 96%.
# RECIPE=rays: 41.1 min, base 96%, b1 0%, b2 0%, d 84%.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl}
GEOSEM=${GEOSEM:-.venv/bin/geosem}
OUT=${OUT:-outputs/demo}
EPISODES=${EPISODES:-200}
EVAL_EPISODES=${EVAL_EPISODES:-50}
STEPS=${STEPS:-}  # WAM steps; empty keeps the recipe's (2600)
RECIPE=${RECIPE:-robust-sharp}  # model/training/recipes.py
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
