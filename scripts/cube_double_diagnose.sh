#!/usr/bin/env bash
# Issue 32's diagnosis, cheapest first: why is PReFlow's refinement timid offline on cube-double, where FEdit's
# editor adds 20 points? Every number lands in docs/results/cube-double/diagnosis/.
#   RUNS=~/preflow-runs/grid-old DATA=~/preflow-data/cube-double-1000 bash scripts/cube_double_diagnose.sh
#   SCREEN=~/preflow-runs/cube-double-screen DATA=... bash scripts/cube_double_diagnose.sh --screen
# RUNS holds the equal-budget grid's trials (their end-of-offline snapshots and metrics.csv: commit 9a590f2's
# runs-archive/cube-double, `git archive 9a590f2 runs-archive/cube-double | tar -x -C "$RUNS"`); DATA the
# 1000-episode play data (scripts/cube_double.sh step 1; its -val.npz gives the held-out states).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export OMP_NUM_THREADS=1
DATA="${DATA:-$ROOT/data/cube-double-1000}"
OUT=docs/results/cube-double/diagnosis

# --screen: does the critic finding (4. below) hold on the screen's data? The same gradient step, at FEdit's move
# size, on the end-of-offline checkpoints of the two recipes as the screen trained them (scripts/cube_double_screen.sh,
# this CPU's generation of the data; the grid's trials trained on another), 100 validation episodes each row.
if [ "${1:-}" = --screen ]; then
  SCREEN="${SCREEN:?the screening trials (SCREEN=...)}"
  mkdir -p "$OUT/screen-data"
  preflow refine-probe --checkpoint "$SCREEN/preflow-recipe/snapshots/step_0050000" \
      --dataset-path "$DATA/cube-double-play-v0.npz" --metrics "$SCREEN/preflow-recipe/metrics.csv" \
      --match-move "$SCREEN/fedit-recipe/snapshots/step_0050000" --episodes 100 --seed 10000 \
      --out "$OUT/screen-data/preflow" --json "$OUT/screen-data/preflow-offline.json" --no-progress
  preflow refine-probe --checkpoint "$SCREEN/fedit-recipe/snapshots/step_0050000" \
      --dataset-path "$DATA/cube-double-play-v0.npz" --match-move "$SCREEN/fedit-recipe/snapshots/step_0050000" \
      --action-noise 0 --episodes 100 --seed 10000 \
      --out "$OUT/screen-data/fedit" --json "$OUT/screen-data/fedit-offline.json" --no-progress
  # Does FEdit's edit act like the steepest step in its box? a + s sign(grad Q) on each critic, s = 0.2 (the box's
  # corner, FEdit's edit scale) and s = 0.1476 (FEdit's measured move 0.738 over sqrt(25) entries, above).
  for method in preflow fedit; do
    preflow refine-probe --checkpoint "$SCREEN/$method-recipe/snapshots/step_0050000" \
        --dataset-path "$DATA/cube-double-play-v0.npz" --sign-step 0.1476,0.2 --episodes 100 --seed 10000 \
        --out "$OUT/screen-data/$method-sign" --json "$OUT/screen-data/$method-sign.json" --no-progress
  done
  exit 0
fi

RUNS="${RUNS:?the grid trials (RUNS=...)}"
GRID="$RUNS/runs-archive/cube-double"
mkdir -p "$OUT"

# 1 + 2 + 3. The refinement's trace over training, its learned mean against the tilt's at 1024 validation states,
# and acting at K = 1 on 100 validation episodes: as trained, with y0 scaled by 0 and 0.5, and a + eta grad Q with
# the eta that matches FEdit's own move (measured on FEdit seed 0's offline checkpoint, step 40,000, the latest
# offline one archived) and with twice that.
preflow refine-probe --checkpoint "$GRID/seed=0__method=preflow/snapshots/step_0050000" \
    --dataset-path "$DATA/cube-double-play-v0.npz" --metrics "$GRID/seed=0__method=preflow/metrics.csv" \
    --match-move "$GRID/seed=0__method=editor/checkpoint" --match-multiples 1,2 --action-noise 0,0.5 \
    --episodes 100 --seed 10000 \
    --out "$OUT/preflow" --json "$OUT/preflow-offline.json" --no-progress

# 4. The same acting rows from FEdit's side, with its own critic: its edit as trained and noise-free, and
# a + eta grad Q with FEdit's critic at the same move size. Is FEdit's critic one a gradient step can act on?
preflow refine-probe --checkpoint "$GRID/seed=0__method=editor/checkpoint" \
    --dataset-path "$DATA/cube-double-play-v0.npz" --match-move "$GRID/seed=0__method=editor/checkpoint" \
    --match-multiples 1,2 --action-noise 0 --episodes 100 --seed 10000 \
    --out "$OUT/fedit" --json "$OUT/fedit-offline.json" --no-progress
