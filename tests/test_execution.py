"""Chunk execution under inference delay on a virtual clock (trainer/execution.py): the bridge's real-time
rule, real OGBench env, real shipped policy."""
from __future__ import annotations

import numpy as np
import pytest

from trainer.envs import make_env
from trainer.evaluation import evaluate, run_episode
from trainer.execution import RealtimeSchedule, evaluate_delayed, request_lead, run_delayed_episode
from trainer.policy import Policy

H = 5


@pytest.fixture(scope="module")
def policy():
    import torch

    torch.set_num_threads(1)
    return Policy.load(None)


@pytest.fixture(scope="module")
def env(policy):
    return make_env(policy.env)


class ActionLog:
    """The env, logging every action env.step receives."""

    def __init__(self, env):
        self.env, self.actions = env, []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, **kwargs):
        self.actions.clear()
        return self.env.reset(**kwargs)

    def step(self, action):
        self.actions.append(np.array(action))
        return self.env.step(action)


class Recording:
    """The shipped policy, remembering the chunk of every decision it made."""

    def __init__(self, policy):
        self.policy, self.chunks = policy, []

    def reset(self, seed):
        self.policy.reset(seed)

    def decide(self, obs, committed=None, guidance=0.0):
        d = self.policy.decide(obs, committed, guidance)
        self.chunks.append(d.chunk)
        return d


def test_the_bridge_runs_the_same_rule():
    from sim_bridge import schedule

    assert schedule.RealtimeSchedule is RealtimeSchedule


@pytest.mark.parametrize("strategy", ["hold", "naive"])
def test_no_delay_is_lockstep_evaluation_bit_for_bit(policy, env, strategy):
    lockstep = evaluate(policy, episodes=3, seed=5, progress=False, env=env)
    delayed = evaluate_delayed(policy, episodes=3, seed=5, delay=0, strategy=strategy, progress=False)
    assert delayed.successes == lockstep.successes
    assert delayed.mean_episode_length == lockstep.mean_episode_length
    assert delayed.mean_return == lockstep.mean_return and delayed.hold_fraction == 0.0
    ep = run_delayed_episode(env, policy, 5, 0, strategy)
    assert (ep.success, ep.length) == run_episode(env, policy, 5)[:2]
    assert [k for _, k in ep.executed] == [t % H for t in range(ep.length)]  # every point of every chunk


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_hold_stands_still_while_thinking_then_runs_the_rest(policy, env, delay):
    rec = Recording(policy)
    ep = run_delayed_episode(env, rec, 0, delay, "hold")
    executed = ep.executed
    # each decision: d ticks of holding (its first d points are past when it arrives), then points d..h-1
    period = delay + (H - delay)
    for t, (decision, k) in enumerate(executed):
        phase = t % period
        assert (decision, k) == ((-1, -1) if phase < delay else (t // period, phase)), (t, executed[:12])
    assert ep.hold_steps == sum(1 for d, _ in executed if d < 0) and ep.decisions == len(rec.chunks)


@pytest.mark.parametrize("delay", [1, 2])
def test_naive_asks_early_and_the_new_chunk_takes_over_at_its_first_executable_point(policy, env, delay):
    rec = Recording(policy)
    ep = run_delayed_episode(env, rec, 0, delay, "naive")
    runs = [(d, k) for d, k in ep.executed if d >= 0]
    assert ep.executed[:delay] == [(-1, -1)] * delay  # start-up: nothing to run yet
    assert all(k >= delay for _, k in runs)  # points before index d are past when a chunk arrives
    # a decision's chunk runs until the next one arrives: no holding after start-up while 2d + 1 <= h
    assert ep.hold_steps == delay
    switches = [i for i in range(1, len(runs)) if runs[i][0] != runs[i - 1][0]]
    assert all(runs[i][1] == delay and runs[i][0] == runs[i - 1][0] + 1 for i in switches)
    assert ep.switch_jumps and ep.inner_deltas


def test_the_env_receives_the_scheduled_points_and_zeros_while_holding(policy, env):
    """What env.step got, tick by tick, is the point the schedule named, or the zero action."""
    rec, logged = Recording(policy), ActionLog(env)
    ep = run_delayed_episode(logged, rec, 1, 2, "naive")
    assert len(logged.actions) == ep.length
    for action, (d, k) in zip(logged.actions, ep.executed):
        expected = np.zeros(5, np.float32) if d < 0 else rec.chunks[d][k]
        assert np.array_equal(action, expected)
    jumps = [np.linalg.norm(np.float64(a) - np.float64(b)) for a, b in zip(logged.actions[1:], logged.actions)]
    after_start_up = jumps[ep.executed.index((0, 2)):]
    assert np.isclose(sum(ep.switch_jumps) + sum(ep.inner_deltas), sum(after_start_up))


def test_each_strategy_is_named_and_mapped_once_and_the_node_and_the_demo_take_them_from_there():
    from preflow_ros.graph import demo
    from preflow_ros.policy_params import PARAMS
    from trainer.execution import EXECUTION, NODE_STRATEGIES, RTC_GUIDANCE, STRATEGIES

    rules = {name: (s.request_lead(2), s.commits, s.guidance, s.decides_as) for name, s in EXECUTION.items()}
    assert rules == {"hold": (0, False, 0.0, "naive"), "naive": (2, False, 0.0, "naive"),
                     "replace": (2, True, 0.0, "replace"), "rtc": (2, True, RTC_GUIDANCE, "rtc")}
    assert STRATEGIES == ("hold", "naive", "replace", "rtc") and NODE_STRATEGIES == ("naive", "replace", "rtc")
    assert {p.name: p for p in PARAMS}["execution"].choices == NODE_STRATEGIES
    for name in STRATEGIES:  # what `preflow demo --execution` asks of the two nodes
        node, bridge = demo.realtime_params({}, {}, 2, name)
        assert node["execution"] == EXECUTION[name].decides_as and bridge["request_lead"] == rules[name][0]


def test_a_strategy_decides_with_the_committed_prefix_only_if_it_commits(policy):
    from trainer.execution import EXECUTION

    obs = np.linspace(-1, 1, policy.obs_dim).astype(np.float32)
    committed = np.array([[0.1, 0.2, -0.3, 0.0, 0.5], [0.05, 0.1, 0.0, 0.2, -0.5]], np.float32)
    chunks = {}
    for name, strategy in EXECUTION.items():
        policy.reset(0)
        chunks[name] = strategy.decide(policy, obs, committed).chunk
    policy.reset(0)
    assert np.array_equal(chunks["hold"], policy.decide(obs).chunk) and np.array_equal(chunks["naive"], chunks["hold"])
    assert np.array_equal(chunks["replace"][:2], committed) and np.array_equal(chunks["rtc"][:2], committed)
    assert not np.array_equal(chunks["replace"], chunks["rtc"])  # guided inpainting, not replacement


def test_strategies_and_delays_are_checked():
    assert request_lead("hold", 3) == 0 and request_lead("naive", 3) == 3 == request_lead("replace", 3)
    with pytest.raises(ValueError, match="unknown execution strategy 'rtc2'"):
        request_lead("rtc2", 1)
    with pytest.raises(ValueError, match="inference delay must be >= 0"):
        run_delayed_episode(None, None, 0, -1, "hold")


@pytest.mark.slow
def test_eval_command_prints_success_and_the_switch_jump(tmp_path):
    import json
    import subprocess
    import sys

    out = tmp_path / "d3.json"
    r = subprocess.run([sys.executable, "-m", "preflow_ros.cli", "eval", "--episodes", "3", "--seed", "0",
                        "--inference-delay", "3", "--execution", "naive", "--no-progress", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "(inference delay 3 steps, naive): success" in r.stdout and "jump at chunk switches" in r.stdout
    result = json.loads(out.read_text())
    assert result["inference_delay"] == 3 and result["execution"] == "naive" and result["episodes"] == 3
    assert result["mean_switch_jump"] > 0 and result["mean_inner_delta"] > 0 and 0 < result["hold_fraction"] < 1
    bad = subprocess.run([sys.executable, "-m", "preflow_ros.cli", "eval", "--inference-delay", "-1",
                          "--episodes", "1", "--no-progress"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "inference delay must be >= 0" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.parametrize("strategy,delay", [("replace", 1), ("replace", 2), ("replace", 3), ("rtc", 2)])
def test_committed_prefix_is_exactly_what_ran_meanwhile(policy, env, strategy, delay):
    """The committed prefix of every decision is what the robot executed during its inference, bit for bit,
    and the chunk then takes over at index d as under `naive`."""
    rec, logged = Recording(policy), ActionLog(env)
    ep = run_delayed_episode(logged, rec, 2, delay, strategy)
    request_ticks = {}
    for t, (d, k) in enumerate(ep.executed):
        if d >= 0:
            request_ticks.setdefault(d, t - k)  # the chunk's stamp: the tick its observation was taken
    for d, t0 in request_ticks.items():
        if d == 0:
            continue  # the first decision has nothing committed: it ran on a hold
        ran = logged.actions[t0:t0 + delay]
        assert len(ran) == delay and np.array_equal(np.stack(ran), rec.chunks[d][:delay]), d
    assert all(k >= delay for d, k in ep.executed if d >= 0)


def test_committed_prefix_leaves_other_decisions_alone(policy):
    obs = np.linspace(-1, 1, policy.obs_dim).astype(np.float32)
    policy.reset(0)
    plain = policy.decide(obs)
    policy.reset(0)
    assert np.array_equal(policy.decide(obs, np.zeros((0, 5), np.float32)).chunk, plain.chunk)
    committed = np.array([[0.1, 0.2, -0.3, 0.0, 0.5], [0.05, 0.1, 0.0, 0.2, -0.5]], np.float32)
    policy.reset(0)
    d = policy.decide(obs, committed)
    assert np.array_equal(d.chunk[:2], committed) and np.array_equal(d.proposals[:, :2], np.broadcast_to(
        committed, (policy.num_proposals, 2, 5)))
    assert not np.allclose(d.chunk[2:], plain.chunk[2:])
    with pytest.raises(ValueError, match="committed actions have shape"):
        policy.decide(obs, np.zeros((6, 5), np.float32))


def test_guided_inpainting_pulls_the_prefix_towards_the_committed_actions():
    """RTC's guidance on a field that ignores it (v = 0): the endpoint moves onto the committed entries
    (weighted error shrinks every step) and the free entries stay where the field puts them."""
    import torch

    from trainer.flows import CommittedPrefix, guidance_weight, guided_inpainting_rollout

    torch.manual_seed(0)
    x0 = torch.randn(3, 6)
    target = torch.zeros(3, 6)
    target[:, :2] = 0.7
    mask = torch.zeros(1, 6)
    mask[0, :2] = 1.0
    x1 = guided_inpainting_rollout(lambda x, t: torch.zeros_like(x), x0, 10, CommittedPrefix(target, mask, 5.0))
    assert torch.allclose(x1[:, 2:], x0[:, 2:])
    assert (x1[:, :2] - 0.7).abs().max() < 0.5 * (x0[:, :2] - 0.7).abs().max()
    assert guidance_weight(0.0, 5.0) == 5.0 and guidance_weight(0.5, 5.0) == 2.0 and guidance_weight(0.9, 5.0) == 5.0
