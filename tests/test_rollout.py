"""The one chunk stepper (trainer/rollout.py) and its callers: early stop, the `clip` argument,
the online loop's stream, and evaluation == sim bridge == re-simulation on the real env."""
from __future__ import annotations

from types import SimpleNamespace

import gymnasium
import numpy as np
import pytest

from trainer.rollout import chunk_steps

pytestmark = pytest.mark.unit
ENV = "cube-single-play-singletask-task1-v0"


class CountingEnv:
    """obs = [steps taken]; terminates (solved) at step `end`, truncates at step `limit`."""

    def __init__(self, end: int | None = None, limit: int = 100):
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.end, self.limit, self.t, self.received, self.resets = end, limit, 0, [], 0

    def reset(self, seed=None):
        self.t, self.resets = 0, self.resets + 1
        return np.zeros(1), {}

    def step(self, action):
        self.received.append(action)
        self.t += 1
        solved = self.t == self.end
        return np.array([float(self.t)]), -1.0, solved, self.t >= self.limit, {"success": solved}


class ScriptedPolicy:
    """Chunks from a list, in order; remembers what it was shown."""

    def __init__(self, chunks):
        self.chunks, self.seen = list(chunks), []

    def reset(self, seed: int) -> None:
        pass

    def decide(self, obs):
        self.seen.append(np.array(obs))
        return SimpleNamespace(chunk=self.chunks.pop(0))


def test_a_chunk_stops_at_the_step_that_ends_the_episode():
    env = CountingEnv(end=3)
    steps = list(chunk_steps(env, np.zeros((5, 2), np.float32)))
    assert len(steps) == len(env.received) == 3  # the last two actions never reach the env
    assert [s.done for s in steps] == [False, False, True] and steps[-1].terminated and steps[-1].success
    assert [float(s.obs[0]) for s in steps] == [1.0, 2.0, 3.0] and all(s.reward == -1.0 for s in steps)
    truncated = list(chunk_steps(CountingEnv(limit=2), np.zeros((5, 2), np.float32)))
    assert len(truncated) == 2 and truncated[-1].truncated and not truncated[-1].terminated


def test_clip_casts_to_the_action_dtype_and_bounds_and_is_off_by_default():
    env = CountingEnv()
    chunk = np.array([[0.5, 2.0], [-3.0, 0.25]])  # float64, out of bounds: as off the wire
    clipped = [s.action for s in chunk_steps(env, chunk, clip=True)]
    assert all(a.dtype == np.float32 for a in clipped)
    assert np.array_equal(clipped, np.array([[0.5, 1.0], [-1.0, 0.25]], np.float32))
    raw = list(chunk_steps(env, chunk))
    assert all(s.action is env.received[-2 + i] for i, s in enumerate(raw))  # what the caller gave, untouched
    assert raw[0].action.dtype == np.float64


def test_the_online_stream_drops_the_rest_of_a_chunk_and_resets_unseeded():
    from trainer.train import _open_loop

    env, policy = CountingEnv(end=4), ScriptedPolicy([np.full((3, 2), k, np.float32) for k in range(4)])
    obs, _ = env.reset(seed=0)
    pairs = [pair for _, pair in zip(range(7), _open_loop(env, policy, obs))]  # the order online_phase zips in
    assert [float(o[0]) for o, _ in pairs] == [0, 1, 2, 3, 0, 1, 2]          # observation before each step
    assert [float(s.obs[0]) for _, s in pairs] == [1, 2, 3, 4, 1, 2, 3]      # ... and after it
    assert [float(s.action[0]) for _, s in pairs] == [0, 0, 0, 1, 2, 2, 2]  # chunk 1 cut by the end
    assert env.resets == 2 and [float(o[0]) for o in policy.seen] == [0, 3, 0]
    assert len(env.received) == 7  # nothing stepped beyond what was asked for


@pytest.fixture
def chunks(monkeypatch):
    """Float32 chunks in bounds, as the policy makes them, enough to reach the time limit. OGBench's
    reset takes two steps from a fresh, unseeded action space to pose the goal and restores only
    qpos/qvel, so the solver's warm start differs from env to env in the last bits; a fixed sample
    makes separate envs comparable bit for bit."""
    monkeypatch.setattr(gymnasium.spaces.Box, "sample", lambda self, *a, **k: np.zeros(self.shape, self.dtype))
    return np.random.default_rng(0).uniform(-1, 1, (45, 5, 5)).astype(np.float32)


def test_evaluation_bridge_and_resimulation_step_the_env_identically(chunks):
    from preflow_ros.viz.mujoco_scene import resimulate
    from sim_bridge.episode import EpisodeRunner
    from trainer.envs import make_env, mujoco_model_data
    from trainer.evaluation import run_episode

    env = make_env(ENV)
    success, length, ret = run_episode(env, ScriptedPolicy(chunks), seed=3)
    runner = EpisodeRunner(ENV, base_seed=3)
    runner.start()
    results = []
    for chunk in chunks.astype(np.float64):  # a ROS message's float64 points
        if runner.active:
            results += runner.execute(chunk)
    outcome = runner.outcome()
    assert (outcome.success, outcome.length, outcome.ret) == (success, length, ret) and length == 200
    assert outcome.reason == "truncated" and not runner.active
    rs = resimulate(env, 3, chunks)
    assert len(rs.rewards) == length and rs.notes == ["episode ended after 40 of 45 recorded chunks"]
    assert np.array_equal(rs.obs[1:], np.stack([r.obs for r in results]))
    assert np.array_equal(rs.rewards, [r.reward for r in results])
    assert mujoco_model_data(env)[1] is env.unwrapped._data  # the simulation's own, not a copy
    assert mujoco_model_data(SimpleNamespace(unwrapped=None)) == (None, None)


def test_a_single_bridge_step_is_a_one_action_chunk(chunks):
    from sim_bridge.episode import EpisodeRunner

    one, many = EpisodeRunner(ENV, base_seed=5), EpisodeRunner(ENV, base_seed=5)
    one.start(), many.start()
    singles = [one.step(a) for a in chunks[0]]
    together = many.execute(chunks[0])
    for a, b in zip(singles, together, strict=True):
        assert (a.stamp_ns, a.start_stamp_ns, a.reward, a.done) == (b.stamp_ns, b.start_stamp_ns, b.reward, b.done)
        assert np.array_equal(a.obs, b.obs) and np.array_equal(a.qpos, b.qpos) and np.array_equal(a.action, b.action)
    assert singles[0].start_stamp_ns < singles[0].stamp_ns == singles[1].start_stamp_ns
