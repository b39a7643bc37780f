#!/usr/bin/env bash
# The main job, with set-up: bash scripts/main.sh [preflow demo args]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup_env.sh"
preflow demo "$@"
