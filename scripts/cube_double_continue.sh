#!/usr/bin/env bash
# Issue 32's cube-double runs, continued from wherever they stand, on this machine or a fresh one:
#   bash scripts/cube_double_continue.sh             # restore, then run the screen and the rerun in the background
#   bash scripts/cube_double_continue.sh --plan      # say what it would restore and queue; start nothing
#   bash scripts/cube_double_continue.sh --archive   # end of a session: the runs' state into runs-archive/
# What it does, in order:
# 1. a frozen work tree for the runs (TREE, default ~/run-tree, at this checkout's commit, with its own .venv), so
#    editing this checkout never changes a run half-way;
# 2. every trial in runs-archive/cube-double-{screen,rerun}/ into RUNS (default ~/preflow-runs), unless the copy
#    there is as far or further (a machine that kept its disk holds newer state than the archive);
# 3. the data, generated if missing (35 min of one core), while the other core scores the finished screening trials
#    on their 100 validation episodes (no data needed);
# 4. two lanes, one per core (1 thread, niced): each runs its share of the unfinished screening trials (shared so
#    the lanes end close together), then the comparison rerun's cells (scripts/cube_double_rerun.sh, a one-worker
#    sweep each on the same folder): a method's as soon as its screen is finished, the rest once the whole screen
#    is; when both lanes are done, the rerun's tables into this checkout's docs/results/cube-double/, then the ship
#    step (scripts/cube_double_ship.sh), which replaces this checkout's trainer/policies/cube-double-task1 only if a
#    rerun PReFlow policy does better.
# Logs: RUNS/*.log. It refuses to start while a run of RUNS is going.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
RUNS="${RUNS:-$HOME/preflow-runs}"
DATA="${DATA:-$HOME/preflow-data/cube-double-1000}"
TREE="${TREE:-$HOME/run-tree}"
SCREEN=$RUNS/cube-double-screen
FOLDERS=(cube-double-screen cube-double-rerun)
going() { pgrep -f -- "$RUNS/cube-double-" >/dev/null; }
# shellcheck source=scripts/run_state.sh
. "$ROOT/scripts/run_state.sh"
# The rerun's PReFlow trials keep their online snapshots in the archive until the ship step has chosen among them
# (scripts/cube_double_ship.sh, SELECT_ONLY=1 as soon as a seed finishes), so it can run on another machine than
# trained them (about 13 MB a snapshot); a selected seed keeps only its exported candidate (candidate-seedS).
SHIP_OUT=$ROOT/docs/results/cube-double/rerun/ship
selecting() {
  [ "$1" = cube-double-rerun ] || return 0
  local run seed unselected=""
  for run in "$RUNS/$1"/seed=*__method=preflow; do
    seed=$(run_seed "$run")
    seed_selected "$SHIP_OUT" "$RUNS/$1" "$seed" || unselected+=$seed
  done
  [ -z "$unselected" ] || echo "seed=[$unselected]__method=preflow"
}

if [ "${1:-}" = "--archive" ]; then
  # Paused while copied, so no checkpoint is half-written; a save caught mid-way is retried after a few seconds.
  pids=$(pgrep -f -- "train .*--out[= ]$RUNS/cube-double-" || true)
  for folder in "${FOLDERS[@]}"; do
    [ -d "$RUNS/$folder" ] || continue
    for try in 1 2 3 4 5; do
      # shellcheck disable=SC2086
      [ -n "$pids" ] && kill -STOP $pids
      ok=0; bash "$ROOT/scripts/archive_runs.sh" "$RUNS/$folder" "$ROOT/runs-archive/$folder" "$(selecting "$folder")" \
          && ok=1
      # shellcheck disable=SC2086
      [ -n "$pids" ] && kill -CONT $pids
      [ $ok = 1 ] && break
      [ "$try" = 5 ] && { echo "error: $folder could not be archived" >&2; exit 2; }
      sleep 20
    done
    for candidate in "$RUNS/$folder"/candidate-seed*/; do  # a selected seed's exported policy (no config.yaml)
      [ -f "$candidate/model.safetensors" ] && cp -r "$candidate" "$ROOT/runs-archive/$folder/"
    done
  done
  exit 0
fi

# A trial's progress: its checkpoint's step, a finished trial above any step, -1 where there is none.
progress() {
  if [ -f "$1/summary.json" ]; then echo 999999999; return; fi
  step_of "$1/checkpoint/train_state.json" 2>/dev/null || echo -1
}
describe() { case $(progress "$1") in 999999999) echo finished;; -1) echo none;; *) echo "step $(progress "$1")";; esac; }
plan=0; [ "${1:-}" = "--plan" ] && plan=1
if [ $plan = 0 ] && going; then
  echo "error: runs of $RUNS are going (pgrep -af -- $RUNS/cube-double-): stop them first" >&2
  exit 2
fi
for folder in "${FOLDERS[@]}"; do
  for archived in "$ROOT/runs-archive/$folder"/*/; do
    [ -d "$archived" ] || continue
    name=$(basename "$archived")
    here="$RUNS/$folder/$name"
    if [[ "$name" == candidate-seed* ]]; then  # an exported policy: restored where missing
      [ -d "$here" ] || { echo "$folder/$name: from the archive"; [ $plan = 1 ] || { mkdir -p "$RUNS/$folder"; cp -r "$archived" "$here"; }; }
      continue
    fi
    if [ "$(progress "$archived")" -gt "$(progress "$here")" ]; then
      echo "$folder/$name: from the archive ($(describe "$archived"); here: $(describe "$here"))"
      [ $plan = 1 ] || { rm -rf "$here"; mkdir -p "$RUNS/$folder"; cp -r "$archived" "$here"; }
    fi
  done
done

# The unfinished screening trials, each to the queue with less work left (its config's steps less its checkpoint's
# step), the longest placed first; then each queue in order of work left: a trial half-way through finishes first.
read -r -d '' split <<'EOF' || true
import json, re, sys
from pathlib import Path
def steps(config):
    return int(re.search(r"^steps:\s*(\d+)", config.read_text(), re.M)[1])
def left(name):  # the least left of the trial here and its archived copy (a --plan has copied nothing yet)
    runs = [Path(root) / name for root in sys.argv[1:3]]
    configs = [r / "config.yaml" for r in runs if (r / "config.yaml").exists()]
    total = steps(configs[0] if configs else Path(sys.argv[3]))  # a trial not started: the recipe's steps
    done = [0]
    for run in runs:
        state = run / "checkpoint" / "train_state.json"
        done.append(total if (run / "summary.json").exists() else
                    json.loads(state.read_text())["step"] if state.exists() else 0)
    return total - max(done)
queues, work = ([], []), [0, 0]
for name in sorted((n for n in sys.argv[4:] if left(n) > 0), key=left, reverse=True):
    i = work.index(min(work))
    queues[i].append(name)
    work[i] += left(name)
print("|".join(" ".join(sorted(q, key=left)) for q in queues))
EOF
names=$(bash "$ROOT/scripts/cube_double_screen.sh" --list | awk '{print $1}')
# shellcheck disable=SC2086
queues=$(python3 -c "$split" "$SCREEN" "$ROOT/runs-archive/cube-double-screen" \
    "$ROOT/trainer/configs/embedded/cube-double-task1.yaml" $names)
QUEUE_A=${queues%%|*}
QUEUE_B=${queues#*|}
echo "queue A: ${QUEUE_A:-(none)}"
echo "queue B: ${QUEUE_B:-(none)}"
echo "then: scripts/cube_double_rerun.sh into $RUNS/cube-double-rerun, then scripts/cube_double_ship.sh"
[ $plan = 1 ] && exit 0

commit=$(git -C "$ROOT" rev-parse HEAD)
if [ -d "$TREE" ]; then git -C "$TREE" checkout -q --detach "$commit"; else git -C "$ROOT" worktree add -q --detach "$TREE" "$commit"; fi
(cd "$TREE" && bash -c '. scripts/setup_env.sh' > "$RUNS/setup.log" 2>&1)
mkdir -p "$RUNS" "$(dirname "$DATA")"
cd "$TREE"
export OMP_NUM_THREADS=1 ROOT RUNS DATA SCREEN QUEUE_A QUEUE_B
# A method's screen is finished when every one of its trials is.
screened() {
  local name
  for name in $(bash scripts/cube_double_screen.sh --list | awk -v m="$1" '$3 == m {print $1}'); do
    [ -f "$SCREEN/$name/summary.json" ] || return 1
  done
}
# One core's work, in order: its screening trials; the rerun cells of each method whose screen is finished (PReFlow's
# need not wait for FEdit's last trial); once the whole screen is, every rerun cell the other lane is not training.
lane() {
  local method
  # shellcheck disable=SC2086
  [ -z "$1" ] || nice -n 10 bash scripts/cube_double_screen.sh $1
  for method in preflow editor; do
    if screened $method; then
      RUNS="$RUNS/cube-double-rerun" OUT="$ROOT/docs/results/cube-double" METHODS=$method WORKERS=1 REPORT=0 \
          nice -n 10 bash scripts/cube_double_rerun.sh
    fi
  done
  select_finished
  until screened preflow && screened editor; do sleep 300; done
  RUNS="$RUNS/cube-double-rerun" OUT="$ROOT/docs/results/cube-double" WORKERS=1 REPORT=0 \
      nice -n 10 bash scripts/cube_double_rerun.sh
  select_finished
}
# The ship step's selection of each PReFlow seed that has finished (its online snapshots need not be archived after).
select_finished() {
  # one lane at a time: the other finds the seeds it selected done
  RUNS="$RUNS/cube-double-rerun" DOCS="$ROOT/docs/results/cube-double" SELECT_ONLY=1 flock "$RUNS/.ship.lock" \
      nice -n 10 bash scripts/cube_double_ship.sh || true
}
pipeline() {
  if [ ! -f "$DATA/cube-double-play-v0-val.npz" ]; then
    .venv/bin/preflow data generate --domain cube-double --episodes 1000 --seed 0 --out "$DATA" &
    nice -n 10 .venv/bin/preflow screen "$SCREEN" --episodes 100 --seed 10000 --proposals 1,8 || true
    wait
  fi
  lane "$QUEUE_A" > "$RUNS/lane-a.log" 2>&1 &
  lane "$QUEUE_B" > "$RUNS/lane-b.log" 2>&1 &
  wait
  RUNS="$RUNS/cube-double-rerun" OUT="$ROOT/docs/results/cube-double" nice -n 10 bash scripts/cube_double_rerun.sh
  RUNS="$RUNS/cube-double-rerun" DOCS="$ROOT/docs/results/cube-double" POLICY="$ROOT/trainer/policies/cube-double-task1" \
      nice -n 10 bash scripts/cube_double_ship.sh
}
nohup bash -c "$(declare -f screened lane select_finished pipeline); pipeline" > "$RUNS/continue.log" 2>&1 &
echo "started (pid $!): tail -f $RUNS/continue.log $RUNS/lane-*.log"
