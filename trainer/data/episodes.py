"""Chunk transitions from recorded episodes (what a policy node's bags hold), and a sampler over them.

One transition per decision, with the online buffer's semantics (`ChunkSampler.chunks_at`):
observation at the decision, the h actions executed from there (what the robot or bridge applied,
zero-padded past the episode's end), the h-step discounted reward, `valid` = the chunk lies inside
the episode, `masks` = 0 iff the episode terminated inside the chunk, and the next decision's
observation. A decision whose next observation was never recorded (the last one of a truncated or
incomplete episode, or a real-time decision that was answered early) has nothing to bootstrap from
and is dropped, counted in `DecisionStats`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from trainer.errors import ConfigError

CHUNK_KEYS = ("observations", "actions", "rewards", "masks", "valid", "terminals", "next_observations")


@dataclass
class RecordedEpisode:
    """The arrays of one episode, as `preflow_ros.bags.transitions` reads them from a bag."""

    decision_obs: np.ndarray        # (M, D) the observation each chunk answered
    decision_stamp_ns: np.ndarray   # (M,)
    chunks: np.ndarray              # (M, h', A) what the policy sent
    rewards: np.ndarray             # (R,) one per env step, in order
    dt_ns: int                      # control period
    executed: np.ndarray | None = None  # (E, A) the action applied at each step, when recorded
    ended: bool = False             # the episode's end is in the record (not cut off by a crash)
    terminated: bool = False        # ... and it ended by termination (success), not by the time limit


@dataclass
class DecisionStats:
    decisions: int = 0
    transitions: int = 0
    no_next_observation: int = 0
    executed_from: str = ""         # "executed_action" or "action_chunk"
    notes: list[str] = field(default_factory=list)


def step_actions(ep: RecordedEpisode, steps: np.ndarray) -> tuple[np.ndarray, str]:
    """(L, A) actions per env step: the executed ones when recorded; else (lockstep) each chunk up to the
    next decision, which is what the bridge executes in lockstep mode."""
    L = len(ep.rewards)
    if ep.executed is not None and len(ep.executed) >= L:
        return ep.executed[:L], "executed_action"
    A = ep.chunks.shape[-1] if ep.chunks.ndim == 3 else 0
    actions = np.zeros((L, A))
    bounds = list(steps) + [L]
    for i, chunk in enumerate(ep.chunks):
        n = max(0, min(bounds[i + 1], L) - bounds[i])
        n = min(n, len(chunk))  # past its last point the bridge holds the zero action
        actions[bounds[i]:bounds[i] + n] = chunk[:n]
    return actions, "action_chunk"


def decision_transitions(ep: RecordedEpisode, horizon: int,
                         discount: float) -> tuple[dict[str, np.ndarray], DecisionStats]:
    stats = DecisionStats(decisions=len(ep.decision_obs))
    D = ep.decision_obs.shape[1] if ep.decision_obs.ndim == 2 else 0
    steps = np.rint((ep.decision_stamp_ns - ep.decision_stamp_ns[0]) / ep.dt_ns).astype(np.int64) if stats.decisions \
        else np.zeros(0, np.int64)
    actions, stats.executed_from = step_actions(ep, steps)
    L, A = len(ep.rewards), actions.shape[1]
    rows = {k: [] for k in CHUNK_KEYS}
    for i, t in enumerate(steps):
        if t >= L:
            break
        n = min(horizon, L - t)
        ends_here = ep.ended and t + n == L
        terminated = ends_here and ep.terminated
        if t + n < L:  # the next observation is the next decision's, if that decision came right then
            if i + 1 >= len(steps) or steps[i + 1] != t + n:
                stats.no_next_observation += 1
                continue
            next_obs = ep.decision_obs[i + 1]
        elif terminated:
            next_obs = ep.decision_obs[i]  # masked out of the TD target: any finite placeholder
        else:
            stats.no_next_observation += 1
            continue
        chunk = np.zeros((horizon, A))
        chunk[:n] = actions[t:t + n]
        rows["observations"].append(ep.decision_obs[i])
        rows["actions"].append(chunk.reshape(-1))
        rows["rewards"].append(float(np.sum(ep.rewards[t:t + n] * discount ** np.arange(n))))
        rows["masks"].append(0.0 if terminated else 1.0)
        rows["valid"].append(1.0 if n == horizon else 0.0)
        rows["terminals"].append(1.0 if ends_here else 0.0)
        rows["next_observations"].append(next_obs)
    stats.transitions = len(rows["observations"])
    shapes = {"observations": (0, D), "next_observations": (0, D), "actions": (0, horizon * A)}
    out = {k: (np.asarray(v, dtype=np.float32) if v else np.zeros(shapes.get(k, (0,)), np.float32))
           for k, v in rows.items()}
    return out, stats


class DecisionBuffer:
    """Chunk transitions held as tensors; `at(index)` returns a batch in `ChunkSampler.chunks_at`'s form."""

    def __init__(self, arrays: dict[str, np.ndarray], device: str | torch.device = "cpu"):
        self.data = {k: torch.as_tensor(arrays[k]).to(device) for k in CHUNK_KEYS}
        self.size = len(self.data["observations"])

    @property
    def device(self) -> torch.device:
        return self.data["observations"].device

    def at(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: self.data[k][index] for k in CHUNK_KEYS if k != "terminals"}

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        return self.at(torch.randint(0, self.size, (batch_size,), generator=generator, device=self.device))


class UnionSampler:
    """Offline chunk starts and recorded decisions in one batch. By default uniform over the union: the
    online phase's rule (new transitions appended to the offline data, sampled uniformly from all). With
    `recorded_share` a fixed fraction of every batch comes from the recorded decisions instead, RLPD's
    symmetric sampling (Ball et al., 2023, "Efficient Online RL with Offline Data"): a few recorded
    episodes beside a million offline transitions would otherwise be ~0.1% of each batch."""

    def __init__(self, offline, recorded: DecisionBuffer, recorded_share: float | None = None):
        self.offline, self.recorded, self.recorded_share = offline, recorded, recorded_share
        self.offline_starts = 0 if offline is None else max(0, offline.size - offline.horizon + 1)
        self.size = self.offline_starts + recorded.size

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        device = self.recorded.device
        if self.recorded_share is not None and self.offline_starts:
            n_rec = round(batch_size * self.recorded_share)
            index = torch.cat([torch.randint(0, self.offline_starts, (batch_size - n_rec,), generator=generator,
                                             device=device),
                               self.offline_starts + torch.randint(0, self.recorded.size, (n_rec,),
                                                                   generator=generator, device=device)])
        else:
            index = torch.randint(0, self.size, (batch_size,), generator=generator, device=device)
        from_offline = index < self.offline_starts
        parts = []
        if from_offline.any():
            parts.append(self.offline.chunks_at(index[from_offline]))
        if (~from_offline).any():
            parts.append(self.recorded.at(index[~from_offline] - self.offline_starts))
        return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}

    def rows(self, start: int, stop: int | None = None) -> dict[str, torch.Tensor]:
        return {}  # nothing online to save with the checkpoint: the bags are the record

    def extend(self, rows) -> None:
        if rows:
            raise ConfigError("a fine-tune from bags has no online replay to restore")
