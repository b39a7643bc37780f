#!/usr/bin/env bash
# Issue 32's cheap test bed: does FEdit's editor add on cube-single where PReFlow's refinement does not? 300 generated
# episodes, the 1000-episode cube-single recipe offline only (15k steps), FEdit (edit scale 0.2, K 1, kappa 0.5) and
# PReFlow (fixed tau 3, the cube-double recipe's temperature) on the same data, then each one's ablation on 100
# validation episodes (seeds 10000+; no test seed). About 2.5 core-hours on a 2-core AMD EPYC in fp32.
#   RUNS=~/preflow-runs/cs300 DATA=~/preflow-data/cube-single-300 bash scripts/cube_single_testbed.sh
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export OMP_NUM_THREADS=1
RUNS="${RUNS:-$ROOT/runs/cs300}"
DATA="${DATA:-$ROOT/data/cube-single-300}"
OUT=docs/results/cube-double/diagnosis/cube-single-testbed
RECIPE=trainer/configs/embedded/cube-single-task1-1000ep.yaml
mkdir -p "$OUT"

[ -f "$DATA/cube-single-play-v0-val.npz" ] || preflow data generate --domain cube-single --episodes 300 --seed 0 --out "$DATA"
# The runs so far trained on this generation (a Zen 3 EPYC's; another CPU can generate other episodes from the seed):
# a run resumed, or compared with them, on other data would not be paired with them.
TESTBED_DATA_SHA256=e557300de36fde68eead8ef48e56c1285cd996a8f9854fbe889809e2acd90dcd
got=$(python -c "from trainer.data.generate import content_digest as d; print(d('$DATA/cube-single-play-v0.npz'))")
if [ "$got" != "$TESTBED_DATA_SHA256" ]; then
    echo "error: $DATA holds other data (sha256 $got) than the test bed's runs ($TESTBED_DATA_SHA256): start the" \
         "test bed afresh in a new RUNS folder and record the new digest here" >&2
    exit 2
fi
train() {  # name, then overrides; skipped when finished, resumed when a checkpoint exists
    local name=$1; shift
    [ -f "$RUNS/$name/summary.json" ] && return
    local resume=(); [ -f "$RUNS/$name/checkpoint/train_state.json" ] && resume=(--resume)
    preflow train --config "$RECIPE" "$@" --steps 15000 --online-steps 0 --dataset-path "$DATA/cube-single-play-v0.npz" \
        --out "$RUNS/$name" --snapshot_interval 5000 --no-progress "${resume[@]}"
}
train fedit --method editor --agent.num_proposals 1
train preflow-tau3 --agent.auto_tau false --agent.tau 3.0

# FEdit acts with K 1; -K 8 isolates its critic's selection as well (its edited chunks ranked, trainer/agents/editor.py)
preflow ablate --checkpoint "$RUNS/fedit/checkpoint" -K 8 --delta 0.2 --episodes 100 --seed 10000 \
    --markdown $OUT/fedit.md --json $OUT/fedit.json
preflow ablate --checkpoint "$RUNS/preflow-tau3/checkpoint" -K 8 --delta 0.1 --episodes 100 --seed 10000 \
    --markdown $OUT/preflow-tau3.md --json $OUT/preflow-tau3.json
preflow screen "$RUNS" --out $OUT --json $OUT/screen.json
