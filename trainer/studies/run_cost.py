"""What a run cost to train, read off its directory: the training time of every segment (`train_seconds`, each
`--resume` summed; trainer/train.py keeps it in the checkpoint and in summary.json) and the precision each segment
trained at (`segments.jsonl`). A run that moved to a machine with bf16 kernels trains the rest of the way in bf16,
so its segments say where."""
from __future__ import annotations

import json
from pathlib import Path


def training_seconds(run: Path) -> float | None:
    """Training time over all segments: summary.json's when finished, else the latest checkpoint's."""
    for path, keys in ((run / "summary.json", ("train_seconds", "wall_time_s")),
                       (run / "checkpoint" / "train_state.json", ("train_seconds",))):
        if path.exists():
            record = json.loads(path.read_text())
            for key in keys:  # older summaries hold only wall_time_s (the last segment's)
                if key in record:
                    return float(record[key])
    return None


def precision_segments(run: Path) -> list[tuple[int, str]]:
    """(first step, precision) of each change of precision over the run's segments."""
    path, changes = run / "segments.jsonl", []
    if path.exists():
        for line in path.read_text().splitlines():
            segment = json.loads(line)
            if not changes or changes[-1][1] != segment["precision"]:
                changes.append((int(segment["step"]), segment["precision"]))
    return changes


def cost_text(seconds: float | None, changes: list[tuple[int, str]]) -> str:
    """A run's `training_seconds` and `precision_segments` as '2.5 h, fp32' or '1.9 h, fp32, bf16 from 20k'."""
    parts = [f"{seconds / 3600:.1f} h"] if seconds is not None else []
    parts += [p if step == 0 else f"{p} from {step / 1000:g}k" for step, p in changes]
    return ", ".join(parts)
