#!/usr/bin/env bash
# cube-double task1 end to end (issue 21): the data, the equal-budget grid, the shipped policy, its ablation and
# the comparison. About 21 core-hours in bf16 on a CPU with bf16 kernels (the grid's six trials about 19, the
# evaluations about 2), about 1.8x that in fp32 (docs/results/cube-double/README.md);
# data, training and every evaluation of select and compare are skipped or read from their caches when already
# done, so rerun the same command after an interruption (eval and ablate replay their episodes, a few minutes).
#   bash scripts/cube_double.sh                  # RUNS=runs/cube-double DATA=data/cube-double-1000 by default
#   RUNS=~/preflow-runs/cube-double bash scripts/cube_double.sh
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export OMP_NUM_THREADS=1  # one torch thread per trial, one trial per core
DATA="${DATA:-$ROOT/data/cube-double-1000}"
RUNS="${RUNS:-$ROOT/runs/cube-double}"
OUT=docs/results/cube-double
RECIPE=$ROOT/trainer/configs/embedded/cube-double-task1.yaml
in_netns() { unshare --net sh -c 'ip link set lo up && exec "$@"' sh "$@"; }

# 1. 1000 play episodes (1,001,000 transitions, OGBench's size) + 100 validation episodes; seeded. The archived
# trials trained on exactly this data (mujoco and ogbench are pinned in setup.py): it is checked before they resume.
GRID_DATA_SHA256=79b79088af260498b73f687cb722236ff57a8e77712f340b4e9e5d7b6c270b64
[ -f "$DATA/cube-double-play-v0-val.npz" ] ||
    preflow data generate --domain cube-double --episodes 1000 --seed 0 --out "$DATA"

# 2. The grid: {PReFlow, QAM, FEdit} x seeds {0, 1}, resumable; trials from runs-archive/ continue where they were.
mkdir -p "$RUNS"
if compgen -G "runs-archive/cube-double/*/config.yaml" >/dev/null; then
    got=$(python -c "from trainer.data.generate import content_digest as d; print(d('$DATA/cube-double-play-v0.npz'))")
    if [ "$got" != "$GRID_DATA_SHA256" ]; then
        echo "error: $DATA holds other data than the archived trials trained on (arrays sha256 $got, expected" \
             "$GRID_DATA_SHA256): generate it with the pinned mujoco/ogbench, or start the grid afresh" \
             "(git rm -r runs-archive/cube-double)" >&2
        exit 2
    fi
    for trial in runs-archive/cube-double/*/; do
        [ -d "$RUNS/$(basename "$trial")" ] || cp -r "$trial" "$RUNS/"
    done
fi
in_netns preflow sweep --grid-file trainer/configs/embedded/cube-double-task1-grid.yaml --workers 2 \
    --set config="$RECIPE" --set dataset_path="$DATA/cube-double-play-v0.npz" --out "$RUNS"

# 3. What ships: the grid's own PReFlow seed 0, its checkpoint chosen among the online snapshots (after the last
# offline step), then K and delta on it; validation seeds only. (A continuation past the grid's budget was planned
# while its validation sat at 0.00-0.15 for 30k online env steps; it reached 0.90-0.95 by 45k-50k, so none is needed.)
RUN="$RUNS/seed=0__method=preflow"
OFFLINE_STEPS=$(awk '/^steps:/ {print $2; exit}' "$RECIPE")
POLICY=trainer/policies/cube-double-task1
preflow select --run "$RUN" --episodes 100 --seed 10000 --min-step $((OFFLINE_STEPS + 1)) -K 1,4,8,16 \
    --delta 0,0.05,0.1,0.2 --markdown $OUT/selection.md --json $OUT/selection.json --export $POLICY

# 4. The test: 100 episodes on seeds nobody selected on, and the ablation at the end of offline and of online.
preflow eval --checkpoint $POLICY --episodes 100 --seed 0 --json $OUT/eval.json
K=$(python -c "import json; print(json.load(open('$OUT/selection.json'))['chosen']['K'])")
D=$(python -c "import json; print(json.load(open('$OUT/selection.json'))['chosen']['delta'])")
preflow ablate --checkpoint "$RUN/snapshots/$(printf 'step_%07d' "$OFFLINE_STEPS")" -K "$K" --delta "$D" \
    --episodes 100 --seed 0 --markdown $OUT/ablation_offline.md --json $OUT/ablation_offline.json
preflow ablate --checkpoint $POLICY --episodes 100 --seed 0 \
    --markdown $OUT/ablation_online.md --json $OUT/ablation_online.json

# 5. The learning curves, offline then online: the shipped run's own, and each method's mean over its seeds.
preflow report "$RUN" --out $OUT/learning-curve --json $OUT/learning-curve/report.json
preflow report "$RUNS" --out $OUT/grid-curves --json $OUT/grid-curves/report.json

# 6. PReFlow against QAM and FEdit: offline -> online on the test seeds, paired, and the online curves.
preflow compare "$RUNS" --episodes 100 --seed 0 --out $OUT/comparison --json $OUT/comparison.json
