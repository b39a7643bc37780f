"""How often a generated play dataset passes through each task's goal: the check behind
docs/results/cube-double/dataset-stats.md.

    python scripts/dataset_stats.py data/cube-double-1000/cube-double-play-v0.npz cube-double 5

For each single task, the dataset relabelled as `preflow train` loads it (ogbench's own relabelling):
the reward histogram (reward = solved subtasks - subtasks), the share of rows at the goal (reward 0) and
of 1000-step episodes that reach it at least once.
"""
from __future__ import annotations

import sys

import numpy as np

from trainer.data.dataset import load_task_datasets


def task_stats(dataset: str, domain: str, task: int) -> dict:
    train, _ = load_task_datasets(f"{domain}-play-singletask-task{task}-v0", dataset)
    rewards, terminals = train["rewards"], train["terminals"]
    ends = np.flatnonzero(terminals > 0)
    starts = np.concatenate([[0], ends[:-1] + 1])
    reached = np.mean([(rewards[s:e + 1] == 0).any() for s, e in zip(starts, ends)])
    values, counts = np.unique(rewards, return_counts=True)
    return {"task": task, "rows": int(len(rewards)), "episodes": int(len(ends)),
            "histogram": {float(v): int(c) for v, c in zip(values, counts)},
            "rows_at_goal": float(np.mean(rewards == 0)), "episodes_reaching_goal": float(reached)}


def main() -> None:
    dataset, domain, tasks = sys.argv[1], sys.argv[2], int(sys.argv[3])
    print("| task | rows | reward histogram | rows at the goal | episodes that reach it |\n|---|---|---|---|---|")
    for task in range(1, tasks + 1):
        s = task_stats(dataset, domain, task)
        hist = ", ".join(f"{v:g}: {c:,}" for v, c in s["histogram"].items())
        print(f"| {task} | {s['rows']:,} | {hist} | {100 * s['rows_at_goal']:.2f}% | "
              f"{100 * s['episodes_reaching_goal']:.1f}% of {s['episodes']} |", flush=True)


if __name__ == "__main__":
    main()
