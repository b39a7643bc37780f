#!/usr/bin/env bash
# Copy a grid's trials into runs-archive/ so the next session (on any machine) resumes them.
#   bash scripts/archive_runs.sh ~/preflow-runs/cube-double runs-archive/cube-double ['seed=0__method=preflow']
# Per trial: config.yaml, segments.jsonl, the logs (metrics.csv, eval.csv, the sweep's train.log tail), the
# evaluation caches (test-eval/, select-eval/, screen-eval/) and the offline-end snapshot
# (snapshots/step_<steps>, which `preflow compare` evaluates). A finished trial (summary.json) keeps its final weights only (checkpoint/
# without the optimizer and replay state); a trial in flight, and a finished offline-only one (online_steps 0: a
# screening trial, which scripts/cube_double_rerun.sh resumes into the online phase), keeps its whole resumable
# checkpoint (weights, Adam, RNG, online replay). The trials matching the optional third argument (a shell pattern) also keep
# their online-phase snapshots, which `preflow select` chooses among. Other snapshots are left out: they are
# not needed to resume, and the archive must stay small (a session may submit at most 256 MiB of diffs).
# Run it once per session with the trials paused (kill -STOP their `preflow train` processes, -CONT after): a
# checkpoint being saved meanwhile is caught (its two halves disagree on the step) and the script stops. Then
# commit runs-archive/ once.
set -euo pipefail
SRC="${1:?usage: archive_runs.sh SWEEP_DIR ARCHIVE_DIR}"
DST="${2:?usage: archive_runs.sh SWEEP_DIR ARCHIVE_DIR}"
SELECTING="${3:-}"
# shellcheck source=scripts/run_state.sh
. "$(dirname "${BASH_SOURCE[0]}")/run_state.sh"
rm -rf "$DST.new"
mkdir -p "$DST.new"
for run in "$SRC"/*/; do
  [ -f "$run/config.yaml" ] || continue
  name=$(basename "$run")
  out="$DST.new/$name"
  mkdir -p "$out"
  for f in config.yaml segments.jsonl metrics.csv eval.csv summary.json; do
    [ -f "$run/$f" ] && cp "$run/$f" "$out/"
  done
  [ -f "$run/train.log" ] && tail -c 20000 "$run/train.log" > "$out/train.log.tail"
  for d in test-eval select-eval screen-eval; do
    [ -d "$run/$d" ] && cp -r "$run/$d" "$out/"
  done
  steps=$(offline_steps "$run")
  snap=$(printf "snapshots/step_%07d" "$steps")
  if [ -d "$run/$snap" ]; then
    mkdir -p "$out/snapshots" && cp -r "$run/$snap" "$out/snapshots/"
  fi
  # shellcheck disable=SC2053
  if [ -n "$SELECTING" ] && [[ "$name" == $SELECTING ]]; then
    for s in "$run"/snapshots/step_*; do
      n=${s##*/step_}
      [[ "$n" =~ ^[0-9]+$ ]] && (( 10#$n > steps )) && cp -r "$s" "$out/snapshots/"
    done
  fi
  [ -d "$run/checkpoint" ] || continue
  mkdir -p "$out/checkpoint"
  online_steps=$(awk '/^online_steps:/ {print $2; exit}' "$run/config.yaml")
  if [ -f "$run/summary.json" ] && [ "${online_steps:-0}" != 0 ]; then
    cp "$run/checkpoint/model.safetensors" "$run/checkpoint/config.json" "$out/checkpoint/"
  else
    cp "$run/checkpoint/"* "$out/checkpoint/"
    if [ "$(step_of "$out/checkpoint/config.json")" != "$(step_of "$out/checkpoint/train_state.json")" ]; then
      echo "error: $run/checkpoint changed while it was copied (pause the trial and run this again)" >&2
      exit 2
    fi
  fi
done
rm -rf "$DST.old"
[ -d "$DST" ] && mv "$DST" "$DST.old"
mv "$DST.new" "$DST"
rm -rf "$DST.old"
du -sh "$DST"/*; du -sh "$DST"
