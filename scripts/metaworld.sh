#!/usr/bin/env bash
# Meta-World's multi-task protocol at this project's scale, resumable stage by stage:
#   collect TASKS (default metaworld/mt50: 50 demos of each task, 64 px) -> train one
#   instruction-conditioned tiny policy per variant (geosem, rgb, plain; the paper's path: the
#   pixel pathway's waypoint recipes read our absolute poses) -> evaluate EVAL_EPISODES new layouts
#   of every task, the table by DP3's difficulty groups, per-task cells in eval_info.json.
# Each stage is skipped when its output is complete; an interrupted training run resumes.
#   TASKS=metaworld/mt10 bash scripts/metaworld.sh    # the ten-task first step
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl}
GEOSEM=${GEOSEM:-.venv/bin/geosem}
TASKS=${TASKS:-metaworld/mt50}
OUT=${OUT:-outputs/$(basename "$TASKS")}
EPISODES=${EPISODES:-50}  # demos per task, the published multi-task protocol's
EVAL_EPISODES=${EVAL_EPISODES:-20}  # per task
VARIANTS=${VARIANTS:-geosem rgb plain}
RECIPE=${RECIPE:-paper}
WORKERS=${WORKERS:-2}
read -r -a train_set <<< "${TRAIN_SET:-}"
mkdir -p "$OUT"

data="$OUT/demos.hdf5"
if [ ! -f "$data" ]; then
    "$GEOSEM" collect "$TASKS" --episodes "$EPISODES" --workers "$WORKERS" --seed 0 --resolution 64 --out "$data"
fi

runs=()
for variant in $VARIANTS; do
    run="$OUT/run-$variant"
    if [ -f "$run/config.json" ]; then
        "$GEOSEM" train "$data" --out "$run" --resume
    else
        "$GEOSEM" train "$data" --variant "$variant" --preset tiny --recipe "$RECIPE" --seed 0 --out "$run" \
            "${train_set[@]}"
    fi
    runs+=("$run")
done

"$GEOSEM" eval "${runs[@]}" --task "$TASKS" --episodes "$EVAL_EPISODES" --workers "$WORKERS" --threads 1 \
    --seed 0 --out "$OUT/eval"
echo "outputs in $OUT"
