#!/usr/bin/env bash
# Idempotent set-up: a virtualenv in .venv with this package (editable) and its test extras.
# Sourced by scripts/main.sh and scripts/test.sh; safe to run on a fresh machine.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${PREFLOW_VENV:-$ROOT/.venv}"
PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
# shellcheck disable=SC1091
. "$VENV/bin/activate"
STAMP="$VENV/.preflow-installed"
if [ ! -f "$STAMP" ] || [ "$ROOT/setup.py" -nt "$STAMP" ]; then
  python -m pip install -q --upgrade pip
  # torch first, pinned to the CPU wheel range (an open range would pull a multi-GB CUDA build)
  python -m pip install -q "torch>=2.4,<2.14"
  python -m pip install -q -e "$ROOT[test,sweep]"
  touch "$STAMP"
fi
export MUJOCO_GL="${MUJOCO_GL:-disable}"
