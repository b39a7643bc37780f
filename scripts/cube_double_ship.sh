#!/usr/bin/env bash
# Issue 32's ship step, after the rerun (scripts/cube_double_rerun.sh): the shipped cube-double-task1 is replaced
# only by a better PReFlow policy, judged on validation seeds and then checked on 300 test episodes.
#   RUNS=~/preflow-runs/cube-double-rerun bash scripts/cube_double_ship.sh
# 1. `preflow select` on each PReFlow seed of the rerun (validation seeds 10000+, 100 episodes): the checkpoint
#    among its online snapshots, then K and delta on it (as scripts/cube_double.sh chose today's policy), exported
#    to RUNS/candidate-seedS. Every evaluation is cached in the run's select-eval/, so a rerun replays nothing.
# 2. The candidate is the seed whose chosen setting scores higher on those same episodes (ties: the lower seed).
# 3. It ships only if it beats the shipped policy's own validation score (its selection.json) and scores >= 0.95 on
#    the 300 test episodes (seeds 0-299), the bar of docs/results/cube-double/README.md. Then it is copied into
#    trainer/policies/cube-double-task1 and ablated at its offline end and its chosen step on the test seeds.
# Everything lands in OUT (default docs/results/cube-double/rerun/ship), the verdict in OUT/verdict.json.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export OMP_NUM_THREADS=1
RUNS="${RUNS:-$ROOT/runs/cube-double-rerun}"
DOCS="${DOCS:-$ROOT/docs/results/cube-double}"
OUT="${OUT:-$DOCS/rerun/ship}"
POLICY="${POLICY:-$ROOT/trainer/policies/cube-double-task1}"
EPISODES="${EPISODES:-100}"            # per selection step (validation seeds 10000+) and per ablation row
TEST_EPISODES="${TEST_EPISODES:-300}"  # test seeds 0+ (fewer, and a lower BAR, only to try the script on a tiny run)
BAR="${BAR:-0.95}"                     # the test success the shipped policy must reach
# shellcheck source=scripts/run_state.sh
. "$ROOT/scripts/run_state.sh"
mkdir -p "$OUT"

shopt -s nullglob
# SELECT_ONLY=1: select each finished seed now and stop (a seed selected as soon as it finishes needs only its
# candidate kept, not its online snapshots, to ship on another machine). A seed already selected (its selection
# JSON here and its candidate exported) is not selected again.
seeds=()
for run in "$RUNS"/seed=*__method=preflow; do   # one selection per core, side by side
  seed=$(run_seed "$run")
  if [ ! -f "$run/summary.json" ]; then
    [ "${SELECT_ONLY:-0}" = 1 ] && continue
    echo "error: $run has not finished: ship after the rerun" >&2; exit 2
  fi
  seeds+=("$seed")
  seed_selected "$OUT" "$RUNS" "$seed" && continue
  preflow select --run "$run" --episodes "$EPISODES" --seed 10000 --min-step $(($(offline_steps "$run") + 1)) \
      -K 1,4,8,16 --delta 0,0.05,0.1,0.2 --markdown "$OUT/selection-seed$seed.md" --json "$OUT/selection-seed$seed.json" \
      --export "$RUNS/candidate-seed$seed" --no-progress > "$OUT/selection-seed$seed.log" 2>&1 &
done
[ ${#seeds[@]} -gt 0 ] || { echo "error: no finished PReFlow run in $RUNS" >&2; exit 2; }
while [ -n "$(jobs -p)" ]; do wait -n || { echo "error: a selection failed (its log: $OUT/selection-seed*.log)" >&2; exit 2; }; done
[ "${SELECT_ONLY:-0}" = 1 ] && exit 0

verdict() {  # the candidate seed, its score, the shipped policy's, and whether it beats it
  python3 - "$OUT" "$DOCS/selection.json" "${seeds[@]}" <<'EOF'
import json, sys
out, shipped_file, seeds = sys.argv[1], sys.argv[2], sys.argv[3:]
scores = {s: json.load(open(f"{out}/selection-seed{s}.json"))["chosen"]["success"] for s in seeds}
best = max(seeds, key=lambda s: (scores[s], -int(s)))
shipped = json.load(open(shipped_file))["chosen"]["success"]
print(best, scores[best], shipped, int(scores[best] > shipped))
EOF
}
read -r SEED SCORE SHIPPED BEATS < <(verdict)
CANDIDATE="$RUNS/candidate-seed$SEED"
echo "candidate: PReFlow seed $SEED, validation $SCORE against the shipped policy's $SHIPPED"
TEST=null
if [ "$BEATS" = 1 ]; then
  preflow eval --checkpoint "$CANDIDATE" --episodes "$TEST_EPISODES" --seed 0 --json "$OUT/eval-test.json"
  TEST=$(python3 -c "import json; print(json.load(open('$OUT/eval-test.json'))['success_rate'])")
fi
SHIP=$(python3 - "$OUT/verdict.json" "$SEED" "$SCORE" "$SHIPPED" "$BEATS" "$TEST" "$BAR" "$TEST_EPISODES" <<'EOF'
import json, sys
path, seed, score, shipped, beats, test, bar = sys.argv[1:8]
test = None if test == "null" else float(test)
ships = beats == "1" and test is not None and test >= float(bar)   # beats: verdict() above
json.dump({"candidate_seed": int(seed), "validation": float(score), "shipped_validation": float(shipped),
           "test": test, "test_episodes": int(sys.argv[8]), "ships": ships,
           "rule": f"ships if validation > shipped_validation and test >= {bar}"}, open(path, "w"), indent=2)
print(int(ships))
EOF
)
cat "$OUT/verdict.json"
[ "$SHIP" = 1 ] || exit 0

rm -rf "$POLICY" && cp -r "$CANDIDATE" "$POLICY"
read -r K D < <(python3 -c "import json; c = json.load(open('$OUT/selection-seed$SEED.json'))['chosen']; print(c['K'], c['delta'])")
RUN="$RUNS/seed=${SEED}__method=preflow"
preflow ablate --checkpoint "$RUN/snapshots/$(printf 'step_%07d' "$(offline_steps "$RUN")")" \
    -K "$K" --delta "$D" --episodes "$EPISODES" --seed 0 --markdown "$OUT/ablation_offline.md" --json "$OUT/ablation_offline.json"
preflow ablate --checkpoint "$POLICY" --episodes "$EPISODES" --seed 0 \
    --markdown "$OUT/ablation_online.md" --json "$OUT/ablation_online.json"
