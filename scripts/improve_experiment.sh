#!/usr/bin/env bash
# The robot-loop measurement of docs/robot-loop.md: `preflow improve` from a weak checkpoint against a
# control that takes the same gradient steps on the offline data alone, both evaluated on held-out seeds.
#   bash scripts/improve_experiment.sh START_CHECKPOINT DATASET.npz [OUT]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup_env.sh"
START="${1:?usage: improve_experiment.sh START_CHECKPOINT DATASET.npz [OUT]}"
DATA="${2:?usage: improve_experiment.sh START_CHECKPOINT DATASET.npz [OUT]}"
OUT="${3:-$ROOT/runs/improve}"
COMMON=(--checkpoint "$START" --rounds 3 --episodes 20 --steps 1500 --dataset-path "$DATA" --eval-episodes 50)
preflow improve "${COMMON[@]}" --out "$OUT/loop"
preflow improve "${COMMON[@]}" --out "$OUT/control" --control
python -c "from pathlib import Path; from preflow_ros.graph.improve import plot_rounds; \
plot_rounds([Path('$OUT/loop'), Path('$OUT/control')], Path('$ROOT/docs/images/improve_rounds.png'))"
