"""Evaluations cached beside the run they measure, so a rerun (or a killed study) plays only what is new.

    row = cached_evaluation(run / "test-eval", checkpoint, episodes=100, seed=0, load=lambda: Policy.load(ckpt))

One JSON file per (checkpoint step, seed, episodes, K, delta). A record also holds the checkpoint's
fingerprint (size and sha256 of its `model.safetensors`) and what plays the episodes (the MuJoCo and ogbench
releases, `EVAL_PROTOCOL`): a run directory retrained under the same name has other weights at the same step,
and another MuJoCo simulates other episodes from the same seeds, so in either case the old result is neither
the new one nor paired with it, and the episodes are played again. Files are written atomically
(trainer/atomic.py), so a study killed mid-write leaves the old record or none, never half of one.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path

from trainer.atomic import atomic_file
from trainer.checkpoint import read_config, resolve_checkpoint
from trainer.evaluation import evaluate

# Bump when trainer/evaluation.py changes what an episode is (seeding, success, chunk execution).
EVAL_PROTOCOL = 1


def simulator() -> dict:
    from importlib.metadata import version

    return {"mujoco": version("mujoco"), "ogbench": version("ogbench"), "protocol": EVAL_PROTOCOL}


def fingerprint(checkpoint: str | Path) -> dict:
    weights = resolve_checkpoint(checkpoint) / "model.safetensors"
    digest = hashlib.sha256()
    with open(weights, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return {"bytes": weights.stat().st_size, "sha256": digest.hexdigest()}


def record_name(step: int, seed: int, episodes: int, k: int, delta: float) -> str:
    return f"step{step:07d}_seed{seed}_n{episodes}_K{k}_delta{delta:g}.json"


def cached_evaluation(cache_dir: str | Path | None, checkpoint: str | Path, episodes: int, seed: int,
                      load: Callable[[], object], k: int | None = None, delta: float | None = None,
                      progress: bool = False, batch: int = 1) -> dict:
    """The evaluation of `checkpoint` at (K, delta) (default: its own) on `episodes` seeded episodes from
    `seed`, from the cache when a record with the same checkpoint fingerprint exists, else played and stored.
    `load()` builds the policy (at the wanted K and delta); it is called only on a miss. `cache_dir` None:
    always played, nothing stored. `batch`: episodes side by side (the record does not depend on it)."""
    config = read_config(checkpoint)
    k = int(config["num_proposals"] if k is None else k)
    delta = round(float(config.get("delta", 0.0) if delta is None else delta), 6)  # float32 in config.json
    step = int(config["step"])
    path = Path(cache_dir) / record_name(step, seed, episodes, k, delta) if cache_dir is not None else None
    prints, sim = fingerprint(checkpoint), simulator()
    if path is not None and path.exists():
        try:
            record = json.loads(path.read_text())
            if record.get("fingerprint") == prints and record.get("simulator") == sim:
                return record
        except json.JSONDecodeError:
            pass  # a damaged record is played again and replaced
    result = evaluate(load(), episodes=episodes, seed=seed, progress=progress, batch=batch)
    record = {"step": step, "seed": seed, "episodes": episodes, "K": k, "delta": delta,
              "success": result.success_rate, "ci95": list(result.success_ci95),
              "mean_length": result.mean_episode_length, "mean_return": result.mean_return,
              "successes": result.successes,
              "checkpoint": str(checkpoint), "fingerprint": prints, "simulator": sim}
    if path is not None:
        with atomic_file(path) as f:
            f.write(json.dumps(record, indent=1).encode())
    return record
