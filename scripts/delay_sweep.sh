#!/usr/bin/env bash
# Success and switch jumps under inference delay, per execution strategy (docs/realtime.md):
#   bash scripts/delay_sweep.sh [CHECKPOINT] [EPISODES] [OUT]
# One `preflow eval --inference-delay D --execution S --json` per cell, d = 0..4 (h = 5), test seeds 0+,
# then the table (OUT/table.md). Cells already written are kept, so a killed sweep continues.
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
python - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
rows = sorted((json.loads(p.read_text()) for p in out.glob("d*_*.json")),
              key=lambda r: (r["inference_delay"], r["execution"]))
lines = ["| d | execution | success (95% CI) | mean length | switch jump | inside chunks | ratio | holding |",
         "|---|---|---|---|---|---|---|---|"]
for r in rows:
    lo, hi = r["success_ci95"]
    ratio = r["mean_switch_jump"] / r["mean_inner_delta"] if r["mean_inner_delta"] else float("nan")
    lines.append(f"| {r['inference_delay']} | {r['execution']} | {r['success_rate']:.2f} ({lo:.2f}-{hi:.2f}) | "
                 f"{r['mean_episode_length']:.1f} | {r['mean_switch_jump']:.3f} | {r['mean_inner_delta']:.3f} | "
                 f"{ratio:.2f} | {100 * r['hold_fraction']:.0f}% |")
(out / "table.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
