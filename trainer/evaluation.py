"""Evaluation in the OGBench single-task env: chunks executed open-loop, episodes seeded.

Episode i of a run with seed S resets the env with seed S + i and the policy's noise with seed S + i,
so in-process and ROS evaluation of the same checkpoint produce identical actions. Chunks are
stepped by trainer/rollout.py (unclipped: the policy's chunks are already in bounds); an episode
ends at terminated/truncated and its success is the final step's `info['success']` (QAM/OGBench).
`evaluate(..., batch=B)` runs B episodes side by side with one batched decision per tick, for a GPU.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from tqdm import tqdm

from trainer.envs import make_env
from trainer.intervals import wilson_interval
from trainer.rollout import chunk_steps


@dataclass
class EvalResult:
    env: str
    episodes: int
    seed: int
    success_rate: float
    success_ci95: tuple[float, float]
    mean_episode_length: float
    mean_return: float
    successes: list[int]

    def as_dict(self) -> dict:
        return asdict(self)


def run_episode(env, policy, seed: int, policy_seed: int | None = None,
                max_steps: int | None = None) -> tuple[bool, int, float]:
    """One episode; returns (success, length, return), the return summed step by step in order. The policy's
    noise is seeded with `seed` too unless `policy_seed` says otherwise (a bag's recorded pair); `max_steps`
    ends it at the first chunk boundary at or past that many steps (an episode that was reset early)."""
    obs, _ = env.reset(seed=seed)
    policy.reset(seed if policy_seed is None else policy_seed)
    length, ret, step = 0, 0.0, None
    while (step is None or not step.done) and (max_steps is None or length < max_steps):
        for step in chunk_steps(env, policy.decide(obs).chunk):
            length, ret, obs = length + 1, ret + step.reward, step.obs
    return step.success, length, ret


class _Slot:
    """One env of a batched evaluation and the episode it is running."""

    def __init__(self, env):
        self.env, self.generator = env, torch.Generator()
        self.episode, self.obs, self.chunk, self.length, self.ret = None, None, [], 0, 0.0

    def start(self, episode: int, seed: int) -> None:
        self.episode, self.chunk, self.length, self.ret = episode, [], 0, 0.0
        self.obs, _ = self.env.reset(seed=seed)
        self.generator.manual_seed(seed)


def run_batched(policy, env_name: str, episodes: int, seed: int, batch: int,
                progress: bool = True) -> list[tuple[bool, int, float]]:
    """`run_episode` for episodes 0..episodes-1 (seeds seed + i), `batch` of them side by side: each control
    tick, every episode whose chunk has run out is decided in one batched call (`Policy.decide_batch`, each
    with its own generator seeded as `run_episode` seeds the policy), then every running episode takes one
    step. MuJoCo steps stay on the CPU; the decision runs on the policy's device."""
    slots = [_Slot(make_env(env_name)) for _ in range(min(batch, episodes))]
    results: list = [None] * episodes
    queue = iter(range(episodes))
    for slot in slots:
        i = next(queue)
        slot.start(i, seed + i)
    bar = tqdm(total=episodes, desc=f"eval {env_name} (batch {len(slots)})", disable=not progress, leave=False)
    running = list(slots)
    while running:
        waiting = [s for s in running if not s.chunk]
        if waiting:
            chunks = policy.decide_batch(np.stack([s.obs for s in waiting]), [s.generator for s in waiting])
            for s, chunk in zip(waiting, chunks):
                s.chunk = list(chunk)
        for s in list(running):
            step = next(chunk_steps(s.env, s.chunk[:1]))
            s.chunk.pop(0)
            s.length, s.ret, s.obs = s.length + 1, s.ret + step.reward, step.obs
            if step.done:
                results[s.episode] = (step.success, s.length, s.ret)
                bar.update(1)
                i = next(queue, None)
                if i is None:
                    running.remove(s)
                else:
                    s.start(i, seed + i)
    bar.close()
    return results


def evaluate(policy, env_name: str | None = None, episodes: int = 50, seed: int = 0,
             progress: bool = True, env=None, batch: int = 1) -> EvalResult:
    """Success over `episodes` seeded episodes. `batch` > 1 runs that many side by side with one batched
    decision per tick (`run_batched`): the same episodes and noise streams, decided to float rounding alike."""
    env_name = env_name or policy.env
    if batch > 1:
        results = run_batched(policy, env_name, episodes, seed, batch, progress)
    else:
        env = env or make_env(env_name)
        results = [run_episode(env, policy, seed + i)
                   for i in tqdm(range(episodes), desc=f"eval {env_name}", disable=not progress, leave=False)]
    succ = [int(s) for s, _, _ in results]
    return EvalResult(env_name, episodes, seed, float(np.mean(succ)), wilson_interval(sum(succ), episodes),
                      float(np.mean([n for _, n, _ in results])), float(np.mean([r for _, _, r in results])), succ)
