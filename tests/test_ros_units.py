"""The ROS runtime's pure parts, without rclpy.init: conversions, chunk acceptance and the real-time
rule, labels, parameter tables vs YAML, the episode runner, the recorder's episode routing and
the policy runtime (real messages, real env, real policy, real recorder)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from ros_helpers import ENV, tiny_checkpoint
from std_msgs.msg import Float32, String

from preflow_ros.interface import conversions
from preflow_ros.interface.labels import action_labels, observation_labels
from preflow_ros.interface.params import ParameterError, check, defaults
from sim_bridge.schedule import ChunkGate, RealtimeSchedule, TimedChunk

REPO = Path(__file__).resolve().parents[1]
DT = 50_000_000


# ---- conversions ----
def test_observation_and_chunk_round_trip_exactly():
    obs = np.random.default_rng(0).normal(size=28)
    msg = conversions.observation_msg(obs, observation_labels(ENV, 28), 123)
    stamp, back = conversions.observation_from_msg(msg, 28)
    assert stamp == 123 and np.array_equal(back, obs)
    chunk = np.random.default_rng(1).uniform(-1, 1, (5, 5)).astype(np.float32)
    msg = conversions.chunk_msg(chunk, 456, DT, action_labels(ENV, 5))
    stamp, actions = conversions.chunk_from_msg(msg, 5, 64)
    assert stamp == 456 and np.array_equal(actions.astype(np.float32), chunk)
    assert [conversions.stamp_to_ns(p.time_from_start) for p in msg.points] == [k * DT for k in range(5)]


@pytest.mark.parametrize("values,reason", [([], "empty"), (np.zeros(27), "wrong_size"),
                                           (np.r_[np.zeros(27), np.nan], "non_finite")])
def test_bad_observations_are_rejected_with_a_reason(values, reason):
    with pytest.raises(conversions.MessageRejected) as e:
        conversions.observation_from_msg(conversions.observation_msg(np.asarray(values, dtype=float), [], 0), 28)
    assert e.value.reason == reason


@pytest.mark.parametrize("chunk,reason", [(np.zeros((0, 5)), "empty"), (np.zeros((65, 5)), "too_long"),
                                          (np.zeros((5, 4)), "wrong_size"), (np.full((5, 5), np.inf), "non_finite")])
def test_bad_chunks_are_rejected_with_a_reason(chunk, reason):
    with pytest.raises(conversions.MessageRejected) as e:
        conversions.chunk_from_msg(conversions.chunk_msg(chunk, 0, DT, []), 5, 64)
    assert e.value.reason == reason


def test_multiarray_layout_is_labelled_row_major():
    a = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    msg = conversions.multiarray_msg(a, ["proposal", "step", "action"])
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [("proposal", 2, 24), ("step", 3, 12),
                                                                     ("action", 4, 4)]
    back, labels = conversions.array_from_multiarray(msg)
    assert np.array_equal(back, a) and labels == ["proposal", "step", "action"]


@pytest.mark.parametrize("text,reason", [("{", "bad_json"), ("[]", "bad_event"), ('{"seed": 1}', "bad_event")])
def test_bad_events_are_rejected(text, reason):
    with pytest.raises(conversions.MessageRejected) as e:
        conversions.event_from_msg(String(data=text))
    assert e.value.reason == reason


# ---- chunk acceptance and the real-time rule ----
def test_gate_accepts_only_the_answer_to_the_outstanding_observation():
    gate = ChunkGate()
    with pytest.raises(conversions.MessageRejected, match="stale"):
        gate.accept(5)  # nothing outstanding
    gate.published(10)
    with pytest.raises(conversions.MessageRejected, match="stale"):
        gate.accept(5)
    gate.accept(10)
    with pytest.raises(conversions.MessageRejected) as e:
        gate.accept(10)
    assert e.value.reason == "duplicate"


def test_realtime_rule_newest_chunk_then_rest_of_previous_then_hold():
    actions = lambda v: np.full((5, 1), float(v))  # noqa: E731
    sched = RealtimeSchedule(request_lead=1)
    sched.add(TimedChunk(0, DT, actions(1)))
    assert sched.action_at(0)[0] == 1 and not sched.needs_observation(3 * DT)
    assert sched.needs_observation(4 * DT)              # one point left: ask for the next chunk
    assert sched.action_at(4 * DT)[0] == 1              # the next one is late: rest of the previous
    assert sched.action_at(5 * DT) is None               # nothing covers t: hold
    sched.add(TimedChunk(4 * DT, DT, actions(2)))       # answers the observation at 4 dt, arrives at 6 dt
    assert sched.action_at(6 * DT)[0] == 2               # its points for 4, 5 dt have passed: skipped
    assert sched.action_at(4 * DT + 3)[0] == 2           # MuJoCo-time rounding lands on the grid


def test_realtime_rule_with_lead_zero_runs_every_point_of_an_on_time_chunk():
    sched = RealtimeSchedule(request_lead=0)
    sched.add(TimedChunk(0, DT, np.arange(5.0)[:, None]))
    assert [sched.action_at(k * DT)[0] for k in range(5)] == [0, 1, 2, 3, 4]
    assert [sched.needs_observation(k * DT) for k in range(6)] == [False] * 5 + [True]


# ---- labels and parameters ----
def test_cube_labels_follow_ogbench_layout():
    labels = observation_labels(ENV, 28)
    assert len(set(labels)) == 28 and labels[0] == "joint_pos/shoulder_pan" and labels[-1] == "block_0_yaw/sin"
    assert observation_labels("puzzle-3x3", 5) == [f"obs/{i:02d}" for i in range(5)]


@pytest.mark.parametrize("module,yaml_file", [("preflow_ros.policy_node", "policy_node.yaml"),
                                              ("sim_bridge.node", "sim_bridge.yaml")])
def test_yaml_files_mirror_the_parameter_tables(module, yaml_file):
    """The parameter files are generated from the tables (scripts/write_param_files.py): the same defaults, and the
    same text, so a description is edited in one place."""
    import importlib
    import runpy

    table = importlib.import_module(module).PARAMS
    path = REPO / "config" / yaml_file
    values = yaml.safe_load(path.read_text())["/**"]["ros__parameters"]
    assert values == defaults(table)
    for spec in table:
        check(spec, spec.default)
    writer = runpy.run_path(str(REPO / "scripts" / "write_param_files.py"))
    assert path.read_text() == writer["render"](path.stem), "run python scripts/write_param_files.py"


def test_parameter_choices_and_bounds_are_enforced():
    from preflow_ros.policy_node import PARAMS

    spec = {p.name: p for p in PARAMS}
    with pytest.raises(ParameterError, match="one of"):
        check(spec["rerun_mode"], "sometimes")
    with pytest.raises(ParameterError, match=">="):
        check(spec["num_proposals"], -1)


# ---- the env side ----
def test_episode_runner_seeds_and_clock_match_evaluation():
    from sim_bridge.episode import EpisodeRunner
    from trainer.envs import make_env

    runner, env = EpisodeRunner(ENV, base_seed=3), make_env(ENV)
    first = runner.start()
    assert first["seed"] == 3 and np.array_equal(runner.obs, env.reset(seed=3)[0])
    steps = runner.execute(np.zeros((300, 5)))
    assert len(steps) == 200 and steps[-1].done and not runner.active   # stops at the time limit
    assert [s.stamp_ns - first["stamp_ns"] for s in steps[:2]] == [DT, 2 * DT]
    second = runner.start()
    assert second["seed"] == 4 and second["stamp_ns"] > steps[-1].stamp_ns  # stamps never repeat
    assert len(runner.joint_names) == len(steps[0].qpos) > 6


# ---- the recorder's episode routing ----
def _js(stamp):
    return conversions.joint_state_msg(["j"], [0.0], [0.0], stamp)


def test_recording_files_late_step_messages_in_their_own_episode(tmp_path):
    from preflow_ros.bags.reader import read_episode
    from preflow_ros.bags.recording import EpisodeRecording
    from preflow_ros.bags.writer import EpisodeRecorder

    rec = EpisodeRecording(EpisodeRecorder(tmp_path, {"run": 1}), ENV)
    ev = lambda e: (e, conversions.event_msg(e))  # noqa: E731
    rec.on_event(*ev({"event": "start", "episode": 0, "seed": 0, "stamp_ns": 0}), 1)
    rec.write("joint_states", _js(0), 2)
    rec.write("reward", Float32(data=-1.0), 3)
    rec.on_event(*ev({"event": "end", "episode": 0, "length": 2, "stamp_ns": 100, "success": False}), 4)
    rec.on_event(*ev({"event": "start", "episode": 1, "seed": 1, "stamp_ns": 200}), 5)
    rec.write("joint_states", _js(200), 6)                 # the next episode's, ahead of the stragglers
    rec.write("joint_states", _js(100), 7)                 # stragglers of episode 0
    rec.write("reward", Float32(data=-1.0), 8)
    rec.write("reward", Float32(data=-2.0), 9)              # episode 0 has its 2 rewards: this is episode 1's
    rec.close()
    first, second = (read_episode(p) for p in sorted(tmp_path.glob("episode_*.mcap")))
    assert first.complete and first.topics["/joint_states"].count == 2 and first.topics["/reward"].count == 2
    assert second.episode["seed"] == 1 and second.topics["/joint_states"].count == 1
    assert list(second.rewards) == [-2.0] and not second.complete  # closed before its end: incomplete


# ---- the policy runtime ----
@pytest.fixture(scope="module")
def runtime_policy(tmp_path_factory):
    from trainer.policy import Policy

    return Policy.load(tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny"))


def test_runtime_reseeds_per_episode_and_answers_a_resent_observation_without_new_noise(runtime_policy):
    from preflow_ros.policy_runtime import PolicyRuntime

    warnings = []
    rt = PolicyRuntime(runtime_policy, warn=warnings.append)
    def obs(stamp, labels=None):
        return conversions.observation_msg(np.full(28, 0.1), labels or rt.expected_labels, stamp)
    rt.on_event(conversions.event_msg({"event": "start", "seed": 5, "stamp_ns": 10}))
    a = rt.answer(obs(10))
    again = rt.answer(obs(10))
    b = rt.answer(obs(20))
    rt.on_event(conversions.event_msg({"event": "start", "seed": 5, "stamp_ns": 30}))
    c = rt.answer(obs(30, labels=["x"] * 28))
    assert again.repeated and again.chunk is a.chunk
    assert np.array_equal(c.decision.chunk, a.decision.chunk) and not np.array_equal(b.decision.chunk, a.decision.chunk)
    runtime_policy.reset(5)
    assert np.array_equal(runtime_policy.decide(np.full(28, 0.1)).chunk, a.decision.chunk)  # == in-process
    assert len(warnings) == 1 and "labels differ" in warnings[0]
    rt.on_event(conversions.event_msg({"event": "end", "stamp_ns": 35}))
    rt.answer(obs(40))  # the next episode's first observation, answered before its start event arrived
    rt.on_event(conversions.event_msg({"event": "start", "seed": 6, "stamp_ns": 40}))
    assert rt.counts["late_episode_start"] == 1
    label = a.trace["policy/q_values"].layout.dim[0].label
    assert label == f"proposal;selected={a.decision.selected}"


def test_runtime_commits_the_previous_chunk_for_the_next_d_ticks(runtime_policy):
    """execution:=replace: d from the parameter or from the p99 latency (in whole control steps, at least 1,
    at most h - 1); the committed prefix is the previous chunk's points at the next d ticks, zeros past it."""
    from preflow_ros.policy_runtime import PolicyRuntime

    rt = PolicyRuntime(runtime_policy, warn=lambda _: None, execution="replace", inference_delay=-1)
    dt = rt.dt_ns
    assert rt.delay_steps() == 1  # no latency measured yet
    for _ in range(10):
        rt.latency.add(int(1.2 * dt))
    assert rt.delay_steps() == 2  # 1.2 periods -> 2 steps
    rt.latency.add(100 * dt)
    assert rt.delay_steps() == runtime_policy.horizon - 1
    rt.inference_delay = 2

    def obs(stamp):
        return conversions.observation_msg(np.full(28, 0.1), rt.expected_labels, stamp)
    rt.on_event(conversions.event_msg({"event": "start", "seed": 1, "stamp_ns": 0}))
    first = rt.answer(obs(0))
    assert np.array_equal(first.decision.chunk[:2], np.zeros((2, 5)))  # nothing ran yet: the bridge holds
    second = rt.answer(obs(3 * dt))
    assert np.array_equal(second.decision.chunk[:2], first.decision.chunk[3:5])  # its points 3, 4 run meanwhile
    third = rt.answer(obs(3 * dt + 4 * dt))
    assert np.array_equal(third.decision.chunk[0], second.decision.chunk[4])
    assert np.array_equal(third.decision.chunk[1], np.zeros(5))  # past the end of the previous chunk: a hold
    assert rt.diagnostics()["execution"] == "replace" and rt.diagnostics()["inference_delay_steps"] == 2
