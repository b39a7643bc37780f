"""Evaluation in the OGBench single-task env: chunks executed open-loop, episodes seeded.

Episode i of a run with seed S resets the env with seed S + i and the policy's noise with seed S + i,
so in-process and ROS evaluation of the same checkpoint produce identical actions. Chunks are
stepped by trainer/rollout.py (unclipped: the policy's chunks are already in bounds); an episode
ends at terminated/truncated and its success is the final step's `info['success']` (QAM/OGBench).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from tqdm import tqdm

from trainer.envs import make_env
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


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion (well-behaved at 0% and 100%)."""
    if n == 0:
        return (0.0, 0.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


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


def evaluate(policy, env_name: str | None = None, episodes: int = 50, seed: int = 0,
             progress: bool = True, env=None) -> EvalResult:
    env_name = env_name or policy.env
    env = env or make_env(env_name)
    results = [run_episode(env, policy, seed + i)
               for i in tqdm(range(episodes), desc=f"eval {env_name}", disable=not progress, leave=False)]
    succ = [int(s) for s, _, _ in results]
    return EvalResult(env_name, episodes, seed, float(np.mean(succ)), wilson_interval(sum(succ), episodes),
                      float(np.mean([n for _, n, _ in results])), float(np.mean([r for _, _, r in results])), succ)
