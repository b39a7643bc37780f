#!/usr/bin/env bash
# fp32 vs bf16 at a fixed budget: the embedded recipe (trainer/configs/embedded/cube-single-task1-1000ep.yaml)
# for 10k steps, same seed, same data, one thread each, run one after the other; then the overlay plot and
# table in docs/bench/precision/. Takes about 40 min on one core of the 2-core Xeon.
#   bash scripts/precision_runs.sh DATASET.npz [RUNS_DIR]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup_env.sh"
DATA="${1:?usage: precision_runs.sh DATASET.npz [RUNS_DIR]}"
RUNS="${2:-$ROOT/runs/precision}"
for precision in bf16 fp32; do
  OMP_NUM_THREADS=1 preflow train --config "$ROOT/trainer/configs/embedded/cube-single-task1-1000ep.yaml" \
    --dataset-path "$DATA" --out "$RUNS/$precision" --precision "$precision" --steps 10000 \
    --eval_interval 2500 --eval_episodes 50 --snapshot_interval 0 --no-progress
done
python -m trainer.studies.compare_runs "$RUNS/fp32" "$RUNS/bf16" --out "$ROOT/docs/bench/precision"
