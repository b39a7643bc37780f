"""Stepping one action chunk through an env: the single loop behind evaluation (trainer/evaluation.py),
online fine-tuning (trainer/train.py), the sim bridge (sim_bridge/episode.py) and re-simulation of a
recorded episode (preflow_ros/viz/mujoco_scene.py).

A chunk's actions go to `env.step` in order and the chunk stops at the step that ends the episode
(terminated, or truncated by the env's time limit); the rest of the chunk is dropped. Steps are
yielded one at a time while the env is in the state right after the step, so a caller can read the
simulation between steps (the bridge's clock and joints, re-simulation's qpos) or do its own work
between them (online updates) and still step the env exactly as every other caller does.

The one thing the callers differ in is an argument: `clip`. Actions that arrive from outside (ROS
messages, bags: float64, any value) are cast to the action space's dtype and clipped to its bounds;
the policy's own chunks are float32 and already clipped (trainer/agents/base.py `clip`) and go to
the env untouched, as QAM does. On such chunks the two are the same bit for bit, which is why ROS
lockstep evaluation equals in-process evaluation (tests/test_ros_lockstep.py).
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Step:
    action: np.ndarray   # what env.step received
    obs: np.ndarray      # the observation after the step
    reward: float        # the env's own reward (the online phase makes it sparse itself)
    terminated: bool     # OGBench single-task envs terminate when the task is solved
    truncated: bool      # the env's time limit (trainer/envs.py DOMAINS episode lengths)
    success: bool        # info['success'] after the step; an episode's success is its last step's

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


def conform(env, action) -> np.ndarray:
    """`action` as the env's action space holds it. The dtype first (float32): float64 arithmetic
    inside the env would round differently from the policy's float32 actions; then the bounds."""
    space = env.action_space
    return np.clip(np.asarray(action, dtype=space.dtype), space.low, space.high)


def chunk_steps(env, chunk: Iterable, clip: bool = False) -> Iterator[Step]:
    """Step `chunk`'s actions in order, yielding each step as it is taken; after the step that ends
    the episode the env is not touched again (a caller may reset it before asking for more)."""
    for action in chunk:
        applied = conform(env, action) if clip else action
        obs, reward, terminated, truncated, info = env.step(applied)
        step = Step(applied, obs, float(reward), bool(terminated), bool(truncated), bool(info.get("success", False)))
        yield step
        if step.done:
            return
