# shellcheck shell=bash
# What a trial folder says about itself, for the scripts that carry runs between sessions (archive_runs.sh,
# cube_double_continue.sh, cube_double_ship.sh). Source it; system python3 only, no venv needed.

# The step a checkpoint file records (config.json, or train_state.json of a resumable checkpoint).
step_of() { python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["step"])' "$1"; }

# A trial's offline gradient steps, from its config.yaml.
offline_steps() { awk '/^steps:/ {print $2; exit}' "$1/config.yaml"; }

# Whether the ship step has selected a rerun PReFlow seed: its selection JSON in the ship step's output folder and
# its candidate exported into the rerun folder (cube_double_ship.sh skips it; the archive keeps the candidate, not
# the seed's online snapshots).
seed_selected() { [ -f "$1/selection-seed$3.json" ] && [ -f "$2/candidate-seed$3/model.safetensors" ]; }

# The seed in a sweep trial's folder name (.../seed=1__method=preflow -> 1).
run_seed() { local s=${1##*/seed=}; echo "${s%%__*}"; }
