#!/usr/bin/env bash
# Regenerate the Rerun screenshots in docs/images/ from fresh recordings, as the web viewer shows them.
#
#   bash scripts/screenshots.sh              # -> docs/images/rerun_{overview,scene,plots}.png
#   bash scripts/screenshots.sh /tmp/shots   # write the PNGs somewhere else
#   KEEP=1 bash scripts/screenshots.sh       # keep the recordings (the script prints where)
#
# 1. `preflow demo --num-proposals 8`: 3 lockstep episodes over ROS 2, the policy node writing
#    preflow.rrd (its live view, K = 8 so there are proposals to compare);
# 2. `preflow replay --rrd` of the demo's episode 1 (the scene re-simulated from the bag);
# 3. scripts/rerun_screenshot.py opens each recording with `rerun --web-viewer` and captures it in
#    headless Chromium over the DevTools protocol, at a chosen step.
# Needs: the project's .venv, Debian's chromium (`apt-get install -y chromium`) and the `websockets`
# package (in .venv through mujoco; else `pip install websockets`). Everything binds to 127.0.0.1.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-docs/images}"
WORK="$(mktemp -d /tmp/preflow-screenshots.XXXXXX)"
if [ -n "${KEEP:-}" ]; then echo "recordings in $WORK"; else trap 'rm -rf "$WORK"' EXIT; fi
# shellcheck disable=SC1091
[ -f .venv/bin/activate ] && . .venv/bin/activate
export OMP_NUM_THREADS=1 MUJOCO_GL=disable
command -v chromium >/dev/null || { echo "needs chromium: apt-get install -y chromium" >&2; exit 2; }

preflow demo --episodes 3 --seed 0 --num-proposals 8 --out "$WORK/demo" --json "$WORK/demo.json" >/dev/null
preflow replay "$WORK/demo/bags/episode_0001.mcap" --no-check --rrd "$WORK/replay.rrd" >/dev/null

# The demo's recording numbers steps across episodes: episode 1 starts just after episode 0's length.
# A few steps into it the gripper is still on its way to the cube (later it holds the cube, which hides
# the paths in the close-up).
STEP=$(python -c "import json, sys; print(json.load(open(sys.argv[1]))['lengths'][0] + 5)" "$WORK/demo.json")
python scripts/rerun_screenshot.py "$WORK/demo/preflow.rrd" "$OUT/rerun_overview.png@$STEP" \
    "$OUT/rerun_plots.png@$STEP:0.55,0.035,1,1"
# The replayed bag (that same episode 1, steps from 0): the re-simulated arm and where it then went.
python scripts/rerun_screenshot.py "$WORK/replay.rrd" "$OUT/rerun_scene.png@5:0,0.035,0.55,0.97"
ls -l "$OUT"/rerun_*.png
