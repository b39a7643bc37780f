"""The critics' training traces side by side (issue 32): the mean and ensemble spread of Q(s, a) over the training
batch's dataset actions, and PReFlow's |grad_a Q| at its refined chunks a + delta y1, from each run's metrics.csv
(no simulator).

    python scripts/critic_trace.py RUN [RUN ...]    # a markdown table, one column per run
"""
import csv
import sys
from pathlib import Path

KEYS = ("critic/q_mean", "critic/q_std", "refine/grad_q_norm")
runs = [Path(p) for p in sys.argv[1:]]
print("| step | " + " | ".join(f"{r.name}: Q(s, a) mean, std, \\|∇Q\\|" for r in runs) + " |")
print("|---" * (len(runs) + 1) + "|")
tables = [{int(row["step"]): row for row in csv.DictReader(open(r / "metrics.csv"))} for r in runs]
for step in (5000, 10000, 15000, 20000, 30000, 40000, 50000):
    if not any(step in t for t in tables):
        continue
    cells = []
    for t in tables:
        row = t.get(step)
        cells.append(", ".join(f"{float(row[k]):.3g}" if row and row.get(k) else "–" for k in KEYS) if row else "–")
    print(f"| {step // 1000}k | " + " | ".join(cells) + " |")
