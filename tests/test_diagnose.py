"""`preflow diagnose` (trainer/studies/diagnose.py): env copies restore exactly, the metrics and the discounted
return on hand-made inputs, start states are `preflow eval`'s episodes, and the command end to end."""
from __future__ import annotations

import json
import shutil
from itertools import islice

import gymnasium
import numpy as np
import pytest

from trainer.studies.diagnose import (
    aggregate,
    copy_env,
    diagnose,
    reward_fn,
    rollout_return,
    spearman,
    start_states,
    state_metrics,
)

ENV = "cube-single-play-singletask-task1-v0"


@pytest.fixture(scope="module")
def env():
    from trainer.envs import make_env

    return make_env(ENV)


@pytest.fixture(scope="module")
def policy():
    from trainer.policy import Policy

    return Policy.load("cube-single-task1")


def _play(env, actions):
    """Observations, rewards, flags and final qpos/qvel after stepping `actions`."""
    from trainer.envs import mujoco_model_data

    steps = [env.step(a) for a in actions]
    _, data = mujoco_model_data(env)
    return (np.stack([s[0] for s in steps]), np.array([s[1:4] for s in steps], dtype=float),
            data.qpos.copy(), data.qvel.copy())


def _same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a, b))


@pytest.mark.unit
def test_copy_env_restores_bit_for_bit(env):
    rng = np.random.default_rng(0)
    env.reset(seed=3)
    for a in rng.uniform(-1, 1, (30, 5)).astype(np.float32):  # move arm and cube away from the reset state
        env.step(a)
    snap = copy_env(env)
    actions = rng.uniform(-1, 1, (15, 5)).astype(np.float32)
    first, second = _play(copy_env(snap), actions), _play(copy_env(snap), actions)
    original = _play(env, actions)              # the env itself, untouched by the copies until now
    assert _same(first, second) and _same(first, original)
    again = _play(env, actions)                 # the same actions without restoring: somewhere else
    assert not np.allclose(first[0], again[0])
    assert _same(_play(copy_env(snap), actions), first)  # stepping the env did not move the snapshot


@pytest.mark.unit
def test_copy_env_keeps_the_time_limit_count(env):
    env.reset(seed=4)
    zero = np.zeros(5, np.float32)
    for _ in range(197):
        env.step(zero)
    copied = copy_env(env)
    truncated = [copied.step(zero)[3] for _ in range(3)]
    assert truncated == [False, False, True]  # TimeLimit's 200 steps counted from the original episode


@pytest.mark.unit
def test_metrics_on_hand_made_rankings():
    q, g = np.array([1.0, 2.0, 3.0, 4.0]), np.array([-40.0, -30.0, -20.0, -10.0])
    perfect = state_metrics(q, g)
    assert perfect["spearman"] == pytest.approx(1.0) and perfect["top1"] and perfect["regret"] == 0.0
    reversed_ = state_metrics(q[::-1].copy(), g)
    assert reversed_["spearman"] == pytest.approx(-1.0) and not reversed_["top1"]
    assert reversed_["regret"] == pytest.approx(30.0) and reversed_["return_random"] == pytest.approx(-25.0)
    # a tie at the best return: picking either is top-1
    assert state_metrics(np.array([0.0, 2.0, 1.0]), np.array([-5.0, -1.0, -1.0]))["top1"]
    assert state_metrics(np.array([2.0, 0.0, 1.0]), np.array([-5.0, -1.0, -1.0]))["top1"] is False
    assert spearman(np.array([1.0, 3.0, 2.0]), np.array([1.0, 2.0, 3.0])) == pytest.approx(0.5)


@pytest.mark.unit
def test_tied_states_are_counted_and_left_out_of_the_ranking_scores():
    q = np.array([1.0, 2.0, 3.0])
    rows = [{**state_metrics(q, g), "spearman_pessimistic": spearman(q, g)}
            for g in (np.array([-3.0, -2.0, -1.0]), np.full(3, -65.0), np.array([-1.0, -2.0, -3.0]))]
    assert rows[1]["tied"] and np.isnan(rows[1]["spearman"])
    agg = aggregate(rows)
    assert agg["states"] == 3 and agg["tied_states"] == 1
    assert agg["spearman"] == pytest.approx(0.0) and agg["top1"] == pytest.approx(0.5)
    assert agg["regret"] == pytest.approx(2.0 / 3)                      # (0 + 0 + 2) / 3
    assert agg["gain_available"] == pytest.approx(agg["return_best"] - agg["return_random"])


class CountingEnv:
    """reward -1 a step; terminates (solved) at step `end`."""

    def __init__(self, end=1000):
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.t, self.end = 0, end

    def step(self, action):
        self.t += 1
        return np.array([float(self.t)]), -1.0, self.t == self.end, False, {}


class ZeroPolicy:
    def __init__(self, h=3):
        self.h, self.resets = h, []

    def reset(self, seed):
        self.resets.append(seed)

    def decide(self, obs):
        from types import SimpleNamespace

        return SimpleNamespace(chunk=np.zeros((self.h, 2), np.float32))


@pytest.mark.unit
def test_rollout_return_discounts_every_env_step():
    chunk, gamma = np.zeros((3, 2), np.float32), 0.9
    env, pol = CountingEnv(), ZeroPolicy()
    g = rollout_return(env, chunk, pol, 7, extra_steps=4, discount=gamma, reward=float)
    assert env.t == 7 and g == pytest.approx(-sum(gamma ** t for t in range(7))) and pol.resets == [7]
    env = CountingEnv(end=5)  # solved inside the continuation: nothing after the terminating step
    assert rollout_return(env, chunk, ZeroPolicy(), 0, 100, gamma, float) == pytest.approx(
        -sum(gamma ** t for t in range(5)))
    assert env.t == 5


@pytest.mark.unit
def test_reward_is_the_training_reward():
    assert reward_fn(ENV)(-1.0) == -1.0 and reward_fn(ENV)(0.0) == 0.0          # cube: the env's own
    sparse = reward_fn("scene-play-singletask-task1-v0")                          # QAM's sparse relabel
    assert (sparse(-3.0), sparse(-1.0), sparse(0.0)) == (-1.0, -1.0, -0.0)


@pytest.mark.unit
def test_start_states_are_eval_episodes_and_rollouts_do_not_disturb_them(env, policy):
    from trainer.policy import Policy

    cont = Policy(policy.agent, policy.config)

    def observations(with_rollouts: bool):
        out = []
        for s in islice(start_states(env, policy, 1, 10_000, 2), 4):
            if with_rollouts:
                rollout_return(copy_env(env), np.zeros((5, 5), np.float32), cont, 1, 10, 0.99, float)
            out.append((s.decision, s.env_step, s.obs.copy()))
        return out

    plain, disturbed = observations(False), observations(True)
    assert [(d, t) for d, t, _ in plain] == [(0, 0), (2, 10), (4, 20), (6, 30)]
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(plain, disturbed))
    obs0, _ = env.reset(seed=10_000)
    assert np.array_equal(plain[0][2], obs0)


@pytest.mark.unit
def test_diagnose_repeats_exactly(policy):
    kwargs = dict(states=1, episodes=1, every=1, seed=10_000, num_proposals=2, horizon_steps=5, progress=False)
    a, b = diagnose(policy, **kwargs), diagnose(policy, **kwargs)
    assert json.dumps(a["per_state"]) == json.dumps(b["per_state"])  # NaN (a tied state) != NaN otherwise
    with pytest.raises(ValueError, match="at least 2"):
        diagnose(policy, **{**kwargs, "num_proposals": 1})


@pytest.mark.unit
def test_cli_end_to_end_writes_sane_json(tmp_path):
    from trainer.cli import main

    out = tmp_path / "d.json"
    assert main(["diagnose", "--checkpoint", "cube-single-task1", "--states", "2", "--num-proposals", "3",
                 "--horizon-steps", "10", "--no-progress", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["states"] == len(r["per_state"]) == 2 and r["num_proposals"] == 3 and r["discount"] == 0.99
    from trainer.checkpoint import read_config

    shipped = read_config("cube-single-task1")
    assert r["env"] == ENV and r["step"] == shipped["step"] and r["policy_num_proposals"] == shipped["num_proposals"]
    for s in r["per_state"]:
        q, g = np.array(s["q"]), np.array(s["returns"])
        assert q.shape == g.shape == (3,) and np.isfinite(q).all()
        assert -15.0 <= g.min() <= g.max() <= 0.0       # at most h + 10 steps of reward -1, discounted
        assert s["return_best"] == g.max() and s["return_pick"] == g[np.argmax(q)] and s["regret"] >= 0
    assert r["return_random"] <= r["return_best"] and 0 <= r["tied_states"] <= 2
    assert np.isnan(r["spearman"]) or -1 <= r["spearman"] <= 1


@pytest.mark.slow  # a whole command end to end
def test_all_snapshots_writes_a_curve(tmp_path):
    from trainer.checkpoint import SHIPPED_POLICIES
    from trainer.cli import main

    run = tmp_path / "run"
    for name, step in (("snapshots/step_0000100", 100), ("checkpoint", 200)):
        shutil.copytree(SHIPPED_POLICIES["cube-single-task1"], run / name)
        cfg = json.loads((run / name / "config.json").read_text())
        (run / name / "config.json").write_text(json.dumps({**cfg, "step": step}))
    assert main(["diagnose", "--checkpoint", str(run), "--all-snapshots", "--states", "1", "--num-proposals", "2",
                 "--horizon-steps", "0", "--no-progress"]) == 0
    lines = (run / "diagnose" / "diagnose.csv").read_text().splitlines()
    assert lines[0].startswith("step,spearman,") and [x.split(",")[0] for x in lines[1:]] == ["100", "200"]
    assert (run / "diagnose" / "diagnose.png").stat().st_size > 1000


@pytest.mark.unit
def test_bad_checkpoints_are_one_line_errors(tmp_path, capsys):
    from trainer.cli import main

    for argv, message in ((["--checkpoint", "no-such-policy"], "no shipped policy named"),
                          (["--checkpoint", str(tmp_path)], "neither a checkpoint"),
                          (["--checkpoint", "cube-single-task1", "--all-snapshots"], "needs a run directory")):
        assert main(["diagnose", *argv, "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
