#!/usr/bin/env bash
# Success and switch jumps under inference delay, per execution strategy (docs/realtime.md):
#   bash scripts/delay_sweep.sh [CHECKPOINT] [EPISODES] [OUT]
# One `preflow eval --inference-delay D --execution S --json` per cell, d = 0..4 (h = 5), test seeds 0+,
# then the table (OUT/table.md, scripts/delay_table.py). Cells already written are kept, so a killed sweep continues.
set -euo pipefail
CKPT="${1:-cube-single-task1}"
EPISODES="${2:-100}"
OUT="${3:-docs/results/realtime/$CKPT}"
STRATEGIES="${STRATEGIES:-hold naive replace rtc}"
mkdir -p "$OUT"
for d in 0 1 2 3 4; do
  for s in $STRATEGIES; do
    f="$OUT/d${d}_${s}.json"
    [ -f "$f" ] || OMP_NUM_THREADS=1 preflow eval --checkpoint "$CKPT" --episodes "$EPISODES" --seed 0 \
        --inference-delay "$d" --execution "$s" --no-progress --json "$f"
  done
done
python "$(dirname "$0")/delay_table.py" "$OUT"
