#!/usr/bin/env bash
# Issue 32's screening: configurations of each method on offline-only runs of the cube-double recipe (50k steps,
# validation every 5k on seeds 10000+), the best of each method chosen with `preflow screen`, and only those go
# online in the rerun comparison. Equal tuning: FEdit gets as many tried configurations on its own knobs as PReFlow.
#   SCREEN=~/preflow-runs/cube-double-screen DATA=~/preflow-data/cube-double-1000 bash scripts/cube_double_screen.sh TRIAL
#   ... bash scripts/cube_double_screen.sh TRIAL1 TRIAL2 ...   # one core's queue: each in turn, finished ones skipped
#   bash scripts/cube_double_screen.sh --list      # the trials and their departures from the recipe
# A trial resumes from its checkpoint when it has one, so the same command continues it after a stop (copy a trial
# from runs-archive/cube-double-screen/ into SCREEN first on a new machine). One thread per trial.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
RECIPE=$ROOT/trainer/configs/embedded/cube-double-task1.yaml

# name | method and overrides on top of the recipe (the recipe is PReFlow's c2 settings: tau 3, delta 0.1, K 8,
# kappa 0.7; FEdit runs as in the grid: K 1, kappa 0.5, edit scale 0.2 unless changed here)
TRIALS=(
  # each method's recipe itself, on this data: the configuration every other trial must beat (the grid's own runs
  # trained on another CPU's generation of the data, so they are not the baseline here)
  "preflow-recipe|--method preflow"
  "fedit-recipe|--method editor --agent.num_proposals 1 --agent.kappa 0.5"
  "preflow-kappa0.5|--method preflow --agent.kappa 0.5"
  "preflow-tau10|--method preflow --agent.tau 10"
  # the refinement's y0 at 0 in the TD targets (and when acting): the diagnosis ruled out its noise at action time
  # only, and found the gap in the critic, so this replaced an auto-tau trial (tau is tested by preflow-tau10)
  "preflow-noise0|--method preflow --agent.action_noise 0"
  "fedit-edit0.1|--method editor --agent.num_proposals 1 --agent.kappa 0.5 --agent.edit_scale 0.1"
  "fedit-kappa0.7|--method editor --agent.num_proposals 1 --agent.kappa 0.7"
  "fedit-edit0.4|--method editor --agent.num_proposals 1 --agent.kappa 0.5 --agent.edit_scale 0.4"
)

if [ "${1:-}" = "--list" ] || [ -z "${1:-}" ]; then
  printf '%s\n' "${TRIALS[@]}" | column -t -s '|'
  exit 0
fi
# shellcheck disable=SC1091
. "$ROOT/scripts/setup_env.sh"
export OMP_NUM_THREADS=1
SCREEN="${SCREEN:-$ROOT/runs/cube-double-screen}"
DATA="${DATA:-$ROOT/data/cube-double-1000}"
# The screen trains on the 1000-episode data as generated on a Zen 3 EPYC (AVX2): its arrays' sha256. `preflow data
# generate` gives these arrays on any x86-64 CPU with AVX2 since its numpy stops at AVX2 (a Zen 5 reproduced them;
# docs/ogbench-data.md); another numpy release could still differ, and a trial must not resume on other data than
# it started on.
SCREEN_DATA_SHA256=cc7f63aa77ca4cc62e8dcba4263aa9d8dd830f58baa40ff886c90043ef97441a
[ -f "$DATA/cube-double-play-v0-val.npz" ] ||
    preflow data generate --domain cube-double --episodes 1000 --seed 0 --out "$DATA"
got=$(python -c "from trainer.data.generate import content_digest as d; print(d('$DATA/cube-double-play-v0.npz'))")
if [ "$got" != "$SCREEN_DATA_SHA256" ] && compgen -G "$SCREEN/*/checkpoint/train_state.json" >/dev/null; then
  echo "error: $DATA holds other data (sha256 $got) than the screen's trials started on ($SCREEN_DATA_SHA256):" \
       "restart the screen on this data (a new SCREEN folder) and record its digest here" >&2
  exit 2
fi
# Several trials run one after another (one core's queue); a finished trial (summary.json) is skipped.
run_trial() {
  local entry name resume
  for entry in "${TRIALS[@]}"; do
    name=${entry%%|*}
    [ "$name" = "$1" ] || continue
    if [ -f "$SCREEN/$name/summary.json" ]; then echo "$name: finished"; return 0; fi
    resume=()
    [ -f "$SCREEN/$name/checkpoint/train_state.json" ] && resume=(--resume)
    # shellcheck disable=SC2086
    preflow train --config "$RECIPE" ${entry#*|} --online-steps 0 --dataset-path "$DATA/cube-double-play-v0.npz" \
        --out "$SCREEN/$name" --no-progress "${resume[@]}"
    return
  done
  echo "no trial named $1; bash $0 --list" >&2
  return 2
}
failed=0
for trial in "$@"; do run_trial "$trial" || { echo "$trial exited $?" >&2; failed=1; }; done
exit $failed
