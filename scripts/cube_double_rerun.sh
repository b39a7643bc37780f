#!/usr/bin/env bash
# Issue 32's rerun of the equal-budget comparison: each method's configuration as `preflow screen` chose it from the
# offline screening (scripts/cube_double_screen.sh; each finished trial scored on the same 100 validation episodes
# from its offline end, about 10 min of a core each), 2 seeds each, the recipe's 50k offline steps + 50k online env
# steps, the same data, networks and test seeds, as one resumable `preflow sweep`, then `preflow compare`.
#   SCREEN=~/preflow-runs/cube-double-screen RUNS=~/preflow-runs/cube-double-rerun \
#       DATA=~/preflow-data/cube-double-1000 bash scripts/cube_double_rerun.sh
# Seed 0 of each method is its chosen screening trial itself (seed 0, the same config and 50k offline steps): it is
# copied in and resumes from its offline end into the online phase, so the screen's offline work is not repeated.
# Rerun the same command after an interruption: finished trials are skipped, the others resume.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export OMP_NUM_THREADS=1
SCREEN="${SCREEN:-$ROOT/runs/cube-double-screen}"
RUNS="${RUNS:-$ROOT/runs/cube-double-rerun}"
DATA="${DATA:-$ROOT/data/cube-double-1000}"
RECIPE=$ROOT/trainer/configs/embedded/cube-double-task1.yaml
OUT="${OUT:-$ROOT/docs/results/cube-double}"   # the tables and curves (scripts/cube_double_continue.sh: its checkout's)
in_netns() { unshare --net sh -c 'ip link set lo up && exec "$@"' sh "$@"; }

# The screen's data (its digest is checked by scripts/cube_double_screen.sh): the rerun trains on the same file.
SCREEN_DATA_SHA256=$(awk -F= '/^SCREEN_DATA_SHA256=/ {print $2}' scripts/cube_double_screen.sh)
got=$(python -c "from trainer.data.generate import content_digest as d; print(d('$DATA/cube-double-play-v0.npz'))")
if [ "$got" != "$SCREEN_DATA_SHA256" ]; then
    echo "error: $DATA holds other data (sha256 $got) than the screen trained on ($SCREEN_DATA_SHA256)" >&2
    exit 2
fi
mkdir -p "$RUNS"
# Two lanes may start this at once: the grid files and the seed-0 copies are made by one at a time.
exec 9> "$RUNS/.grid.lock"
flock 9
preflow screen "$SCREEN" --episodes 100 --seed 10000 --proposals 1,8 --out $OUT/screen --json $OUT/screen/screen.json \
    --rerun-grid "$RUNS/grid.yaml" --seeds 0,1
mkdir -p "$OUT/rerun" && cp "$RUNS/grid.yaml" "$OUT/rerun/grid.yaml"  # each method's chosen settings, in the docs
# METHODS="preflow": only those methods' cells (a lane, scripts/cube_double_continue.sh: a method whose screening
# trials have all finished need not wait for the other's); the grid file is the full one with its method axis cut.
GRID=$RUNS/grid.yaml
if [ -n "${METHODS:-}" ]; then
  GRID=$RUNS/grid-${METHODS// /-}.yaml
  python -c "import sys, yaml; g = yaml.safe_load(open(sys.argv[1])); g['grid']['method'] = sys.argv[3].split(); \
yaml.safe_dump(g, open(sys.argv[2], 'w'), sort_keys=False)" "$RUNS/grid.yaml" "$GRID" "$METHODS"
fi
for method in $(python -c "import yaml; print(' '.join(yaml.safe_load(open('$GRID'))['grid']['method']))"); do
    src=$(python -c "import yaml; print(yaml.safe_load(open('$RUNS/grid.yaml'))['screened']['$method']['run'])")
    dst="$RUNS/seed=0__method=$method"
    if [ ! -d "$dst" ]; then
        [ "$(awk '/^seed:/ {print $2; exit}' "$src/config.yaml")" = 0 ] || { echo "error: $src is not seed 0" >&2; exit 2; }
        cp -r "$src" "$dst" && rm -f "$dst/summary.json"  # unfinished for the sweep: it resumes into online
    fi
done
exec 9>&-  # the lock goes with the descriptor: the sweep below must not hold it
# WORKERS=1 for a lane: two sweeps may share this folder, each leaving the cells the other trains to it.
in_netns preflow sweep --grid-file "$GRID" --workers "${WORKERS:-2}" --set config="$RECIPE" \
    --set dataset_path="$DATA/cube-double-play-v0.npz" --out "$RUNS"
[ "${REPORT:-1}" = 1 ] || exit 0
preflow compare "$RUNS" --episodes 100 --seed 0 --out $OUT/rerun --json $OUT/rerun/comparison.json
preflow report "$RUNS" --out $OUT/rerun/curves --json $OUT/rerun/curves/report.json
