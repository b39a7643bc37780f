# shellcheck shell=bash
# What a trial folder says about itself, for the scripts that carry runs between sessions (archive_runs.sh,
# cube_double_continue.sh, cube_double_ship.sh). Source it; system python3 only, no venv needed.

# The step a checkpoint file records (config.json, or train_state.json of a resumable checkpoint).
step_of() { python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["step"])' "$1"; }

# A trial's offline gradient steps, from its config.yaml.
offline_steps() { awk '/^steps:/ {print $2; exit}' "$1/config.yaml"; }
