#!/usr/bin/env bash
# The shipped cube-double policy's run: the grid's PReFlow seed 0, continued online past the grid's budget in a
# run of its own (the grid trial stays as the comparison measured it). Step 3 of scripts/cube_double.sh; run it by
# hand beside the sweep as soon as that trial has finished, so no core waits (runs-archive/README.md).
#   RUNS=runs/cube-double DATA=data/cube-double-1000 bash scripts/cube_double_ship.sh
# At 50k online env steps the grid trial is far from solving the task (docs/results/cube-double/README.md), and
# here an env step costs ~3 ms against ~120 ms for an update, so the continuation buys more episodes per update:
# 200k more env steps at one update per 4 (50k updates), to the 250k online env steps at which QAM's published
# curves (scripts/qam_exp_data.py) have every method near 90-100%. Rerunning it resumes, or does nothing when done.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export OMP_NUM_THREADS=1
DATA="${DATA:-$ROOT/data/cube-double-1000}"
RUNS="${RUNS:-$ROOT/runs/cube-double}"
RUN="$RUNS/seed=0__method=preflow"
SHIP="$RUNS-ship/seed=0__method=preflow"
if [ ! -d "$SHIP" ]; then
    [ -f "$RUN/summary.json" ] || { echo "error: $RUN has not finished" >&2; exit 2; }
    mkdir -p "$SHIP" && cp -r "$RUN/." "$SHIP/"  # its state at the grid's end, without the grid's snapshots and caches
    rm -rf "$SHIP/summary.json" "$SHIP/snapshots" "$SHIP/test-eval" "$SHIP/select-eval"
fi
[ -f "$SHIP/summary.json" ] || preflow train --config trainer/configs/embedded/cube-double-task1.yaml \
    --dataset_path "$DATA/cube-double-play-v0.npz" --online_steps 250000 --utd 0.25 --eval_interval 10000 \
    --snapshot_interval 25000 --out "$SHIP" --resume --no-progress
