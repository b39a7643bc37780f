"""Observation specs, command adapters and the control loop without a graph: real messages, the real env, the
real policy runtime. The DDS side (lockstep through standard topics, 500 Hz, sim time) is tests/test_ros_robot.py."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from ros_helpers import ENV, tiny_checkpoint
from std_msgs.msg import Float64MultiArray

from preflow_ros.control_loop import ControlClock, ControlLoop
from preflow_ros.interface import commands as cmd
from preflow_ros.interface import conversions, topics
from preflow_ros.interface.observation_spec import (
    ObservationAssembler,
    ObservationUnavailable,
    SpecError,
    load_spec,
    parse_spec,
    standard_spec,
    standard_spec_data,
)

REPO = Path(__file__).resolve().parents[1]
SPECS = REPO / "config" / "observation_specs"
DT = 50_000_000


def standard_messages(runner, step) -> dict:
    """What the sim bridge publishes for one state (sim_bridge/node.py: publish_step)."""
    robot = step.robot
    msgs = {topics.JOINT_STATES: conversions.joint_state_msg(runner.joint_names, step.qpos, step.qvel, step.stamp_ns),
            topics.EFFECTOR_POSE: conversions.pose_msg(robot.effector_pos, robot.effector_quat, "world", step.stamp_ns),
            topics.GRIPPER_STATE: conversions.gripper_state_msg(robot.gripper_opening, robot.gripper_contact,
                                                                step.stamp_ns)}
    for i, (position, quat) in enumerate(robot.cubes):
        msgs[topics.cube_pose(i)] = conversions.pose_msg(position, quat, "world", step.stamp_ns)
    return msgs


# ---- the standard spec ----
@pytest.mark.parametrize("env", [ENV, "cube-double-play-singletask-task1-v0"])
def test_the_standard_spec_rebuilds_ogbench_vector_bit_for_bit(env):
    """Every state of an episode of random actions (the gripper opening, closing, touching): the vector assembled
    from the bridge's standard messages equals the env's own observation exactly, in float64."""
    from sim_bridge.episode import EpisodeRunner

    runner = EpisodeRunner(env, base_seed=0)
    runner.start()
    assembler, step = ObservationAssembler(standard_spec(env)), runner.initial_step()
    rng = np.random.default_rng(0)
    for _ in range(80):
        for topic, msg in standard_messages(runner, step).items():
            assembler.update(topic, msg, 0)
        stamp, obs = assembler.assemble(step.stamp_ns, max_age_ns=1)
        assert stamp == step.stamp_ns and obs.dtype == np.float64
        assert np.array_equal(obs, step.obs), np.flatnonzero(obs != step.obs)
        step = runner.step(rng.uniform(-1, 1, runner.action_dim))
    assert runner.joint_names[:6] == [f"{j}_joint" for j in ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1",
                                                             "wrist_2", "wrist_3")]


def test_the_shipped_specs_parse_and_the_sim_one_is_the_standard_spec():
    sim = yaml.safe_load((SPECS / "sim_standard.yaml").read_text())
    assert sim == standard_spec_data(1)
    assert load_spec(str(SPECS / "sim_standard.yaml"), ENV, 28).size == 28
    arm = load_spec(str(SPECS / "arm7_effector_pose.yaml"), "my-arm", 22)
    assert arm.effector_pose == "franka_robot_state_broadcaster/current_pose" and len(arm.joint_command.joints) == 7
    assert load_spec("flat", ENV, 28) is None and load_spec("", ENV, 28) is None


@pytest.mark.parametrize("data,message", [
    ({"observation": []}, "non-empty `observation:`"),
    ({"observation": [{"topic": "js", "type": "sensor_msgs/msg/JointState", "field": "position", "joints": ["a"]}],
      "extra": 1}, "unknown key(s) ['extra']"),
    ({"observation": ["joint_states"]}, "entry 0: must be a mapping"),
    ({"observation": [{"topic": "js", "type": "sensor_msgs/msg/Imu"}]}, "entry 0 (js): type 'sensor_msgs/msg/Imu'"),
    ({"observation": [{"topic": "js", "type": "sensor_msgs/JointState", "field": "torque", "joints": ["a"]}]},
     "field: one of position, velocity, effort"),
    ({"observation": [{"topic": "p", "type": "geometry_msgs/msg/PoseStamped", "fields": ["position.w"]}]},
     "unknown field(s) ['position.w']"),
    ({"observation": [{"topic": "p", "type": "geometry_msgs/msg/PoseStamped", "fields": ["position.x", "position.y"],
                       "scale": [1, 2, 3]}]}, "scale has 3 values for 2 fields"),
    ({"observation": [{"topic": "p", "type": "geometry_msgs/msg/PoseStamped", "fields": ["position.x"],
                       "offset": ".nan"}]}, "offset must be a number"),
    ({"observation": [{"topic": "a", "type": "std_msgs/msg/Float64MultiArray", "slice": [3, 1]}]},
     "slice: [start, stop] with 0 <= start < stop"),
    ({"observation": [{"topic": "x", "type": "std_msgs/msg/Float64MultiArray", "slice": [0, 1]},
                      {"topic": "x", "type": "geometry_msgs/msg/PoseStamped", "fields": ["position.x"]}]},
     "read as Float64MultiArray and as PoseStamped"),
    ({"observation": [{"topic": "a", "type": "std_msgs/msg/Float64MultiArray", "slice": [0, 1]}],
      "effector_pose": "a"}, "effector_pose: 'a' is not a PoseStamped topic"),
])
def test_a_malformed_spec_is_one_line_naming_what_is_wrong(data, message):
    with pytest.raises(SpecError) as e:
        parse_spec(data, "my.yaml")
    assert message in str(e.value) and "\n" not in str(e.value) and str(e.value).startswith("observation_spec my.yaml")


def test_a_spec_is_checked_against_the_checkpoint(tmp_path):
    with pytest.raises(SpecError, match="builds 28 values, the checkpoint's observation has 30"):
        load_spec("standard", ENV, 30)
    with pytest.raises(SpecError, match="covers OGBench's cube tasks"):
        load_spec("standard", "puzzle-3x3-play-singletask-task1-v0", 30)
    with pytest.raises(SpecError, match="not flat, standard, or a readable YAML file"):
        load_spec(str(tmp_path / "missing.yaml"), ENV, 28)
    (tmp_path / "bad.yaml").write_text("observation: [unclosed")
    with pytest.raises(SpecError, match="not valid YAML") as e:
        load_spec(str(tmp_path / "bad.yaml"), ENV, 28)
    assert "\n" not in str(e.value)


# ---- assembling ----
MIXED = {"observation": [
    {"topic": "js", "type": "sensor_msgs/msg/JointState", "field": "velocity", "joints": ["b", "a"], "scale": 2.0},
    {"topic": "arr", "type": "std_msgs/msg/Float64MultiArray", "slice": [1, 3], "offset": [1.0, 0.0]},
    {"topic": "tw", "type": "geometry_msgs/msg/TwistStamped", "fields": ["angular.z"]}]}


def mixed_messages(stamp_ns: int):
    from geometry_msgs.msg import TwistStamped

    twist = TwistStamped()
    twist.header.stamp, twist.twist.angular.z = conversions.ns_to_stamp(stamp_ns), 0.5
    return {"js": conversions.joint_state_msg(["a", "b", "c"], [0.0, 0.0, 0.0], [1.0, 2.0, 3.0], stamp_ns),
            "arr": Float64MultiArray(data=[9.0, 4.0, 5.0, 6.0]), "tw": twist}


def test_fields_by_name_slice_and_path_with_offset_and_scale():
    assembler = ObservationAssembler(parse_spec(MIXED, "mixed"))
    for topic, msg in mixed_messages(100).items():
        assembler.update(topic, msg, received_ns=120)
    stamp, obs = assembler.assemble(now_ns=150)
    assert obs.tolist() == [4.0, 2.0, 3.0, 5.0, 0.5]   # joints by name (b, a) * 2; data[1:3] - (1, 0); angular.z
    assert stamp == 100                                 # the oldest source: the array is aged by its arrival (120)


def test_freshness_completeness_and_episode_start_gate_a_decision():
    assembler = ObservationAssembler(parse_spec(MIXED, "mixed"))
    msgs = mixed_messages(1_000)
    assembler.update("js", msgs["js"], 1_000)
    with pytest.raises(ObservationUnavailable, match="nothing received yet on \\['arr', 'tw'\\]") as e:
        assembler.assemble(1_000)
    assert e.value.counter == "incomplete_ticks"
    assembler.update("arr", msgs["arr"], 5_000)
    assembler.update("tw", msgs["tw"], 0)
    assert assembler.assemble(5_000, max_age_ns=4_000)[0] == 1_000       # 4000 ns old: still fresh
    with pytest.raises(ObservationUnavailable, match="stale: js 0.000 s old, tw") as e:
        assembler.assemble(5_001, max_age_ns=4_000)
    with pytest.raises(ObservationUnavailable, match="before_episode") as e:
        assembler.assemble(5_000, not_before_ns=2_000)                  # the array has no stamp: not judged
    assert e.value.counter == "before_episode_ticks"


def test_a_message_that_does_not_fit_is_rejected_and_the_reading_kept():
    assembler = ObservationAssembler(parse_spec(MIXED, "mixed"))
    for topic, msg in mixed_messages(100).items():
        assembler.update(topic, msg, 100)
    before = assembler.assemble(100)[1]
    bad = {"missing_joint": ("js", conversions.joint_state_msg(["a"], [0.0], [1.0], 200)),
           "wrong_size": ("arr", Float64MultiArray(data=[1.0, 2.0])),
           "non_finite": ("js", conversions.joint_state_msg(["a", "b"], [0.0, 0.0], [np.nan, 1.0], 200))}
    for reason, (topic, msg) in bad.items():
        with pytest.raises(conversions.MessageRejected) as e:
            assembler.update(topic, msg, 200)
        assert e.value.reason == reason
    empty_velocity = conversions.joint_state_msg(["a", "b"], [0.0, 0.0], [], 200)
    with pytest.raises(conversions.MessageRejected, match="0 velocity values for 2 joints"):
        assembler.update("js", empty_velocity, 200)
    assert np.array_equal(assembler.assemble(100)[1], before)


# ---- command adapters ----
def test_a_twist_carries_a_float32_action_exactly_and_a_hold_is_the_zero_twist():
    twist = cmd.TwistCommands(standard_spec(ENV).action_scale, "world")
    actions = np.random.default_rng(0).uniform(-1, 1, (200, 5)).astype(np.float32)
    for a in actions:
        (_, gripper), (_, msg) = twist.tick(7 * DT, a, DT)
        stamp, rates = cmd.twist_from_msg(msg, "world")
        _, rate = cmd.gripper_rate_from_msg(gripper)
        back = cmd.action_from_twist(rates, rate, np.array([0.05, 0.05, 0.05, 0.3, 1.0]), DT)
        assert stamp == 7 * DT and np.array_equal(back.astype(np.float32), a)
    msg = twist.tick(0, np.array([1.0, 0.0, -0.5, 1.0, 0.0]), DT)[1][1].twist
    assert (msg.linear.x, msg.linear.z, msg.angular.z) == pytest.approx((1.0, -0.5, 6.0))  # 0.05 m, 0.3 rad in 0.05 s
    (_, gripper), (_, zero) = twist.hold(0, None, DT)
    assert cmd.twist_from_msg(zero, "world")[1].tolist() == [0.0] * 4 and gripper.velocity.tolist() == [0.0]


@pytest.mark.parametrize("frame,angular_x,reason", [("base", 0.0, "wrong_frame"), ("world", 0.1, "unsupported"),
                                                    ("world", float("nan"), "non_finite")])
def test_the_bridge_rejects_a_twist_it_cannot_apply(frame, angular_x, reason):
    msg = cmd.twist_msg(np.zeros(4), frame, 0)
    msg.twist.angular.x = angular_x
    with pytest.raises(conversions.MessageRejected) as e:
        cmd.twist_from_msg(msg, "world")
    assert e.value.reason == reason


def test_a_pose_target_is_the_current_pose_moved_by_the_delta():
    current = conversions.pose_msg([0.4, 0.1, 0.2], cmd.about_z(0.5), "base", 0)
    pose = cmd.PoseCommands((0.05, 0.05, 0.05, 0.3, 1.0), {"effector": current}, "effector")
    (_, gripper), (_, target) = pose.tick(DT, np.array([1.0, -0.5, 0.0, 1.0, 0.5]), DT)
    p, o = target.pose.position, target.pose.orientation
    assert (p.x, p.y, p.z) == pytest.approx((0.45, 0.075, 0.2)) and target.header.frame_id == "base"
    assert 2 * np.arctan2(o.z, o.w) == pytest.approx(0.5 + 0.3)     # turned by 0.3 rad about z
    assert gripper.velocity[0] == pytest.approx(0.5 / 0.05)          # openings per second
    held = pose.hold(DT, None, DT)[1][1].pose
    assert (held.position.x, held.orientation.z) == pytest.approx((0.4, np.sin(0.25)))  # the stay: the current pose
    assert cmd.PoseCommands((1,) * 5, {}, "effector").tick(0, None, DT) == []          # nothing heard: nothing sent


def test_joint_targets_are_absolute_positions_of_named_joints():
    spec = parse_spec({"observation": [{"topic": "js", "type": "sensor_msgs/msg/JointState", "field": "position",
                                        "joints": ["j1", "j2"]}],
                       "joint_command": {"topic": "js", "joints": ["j2", "j1"], "scale": [0.1, 0.2]}}, "arm")
    messages = {"js": conversions.joint_state_msg(["j1", "j2"], [1.0, 2.0], [], 0)}
    adapter = cmd.make_commands("joint_trajectory", spec, 2, "world", messages)
    from types import SimpleNamespace

    answer = SimpleNamespace(sent=np.array([[1.0, 1.0], [1.0, -1.0]], dtype=np.float32), stamp_ns=3 * DT)
    ((topic, traj),) = adapter.decision(answer, DT)
    assert topic == topics.JOINT_TRAJECTORY_COMMAND and traj.joint_names == ["j2", "j1"]
    np.testing.assert_allclose([p.positions for p in traj.points], [[2.1, 1.2], [2.2, 1.0]])  # accumulated
    assert [conversions.stamp_to_ns(p.time_from_start) for p in traj.points] == [DT, 2 * DT]
    ((_, hold),) = adapter.hold(3 * DT, None, DT)
    assert [list(p.positions) for p in hold.points] == [[2.0, 1.0]]                 # the stay: where they are
    from dataclasses import replace

    absolute = cmd.JointTrajectoryCommands(replace(spec.joint_command, relative=False), messages)
    np.testing.assert_allclose(absolute.targets(answer.sent, np.zeros(2)), [[0.1, 0.2], [0.1, -0.2]])


def test_an_interface_the_policy_or_spec_cannot_serve_is_a_configure_error():
    spec = standard_spec(ENV)
    with pytest.raises(cmd.CommandError, match="needs an observation_spec"):
        cmd.make_commands("twist", None, 5, "world", {})
    with pytest.raises(cmd.CommandError, match="takes \\(dx, dy, dz, dyaw, dgripper\\) actions"):
        cmd.make_commands("pose", spec, 7, "world", {})
    with pytest.raises(cmd.CommandError, match="joint_command with one joint per action dimension"):
        cmd.make_commands("joint_trajectory", spec, 5, "world", {})
    assert isinstance(cmd.make_commands("chunk", None, 5, "world", {}), cmd.ChunkCommands)


# ---- the control clock and loop ----
def test_the_control_clock_keeps_its_grid_skips_missed_ticks_and_restarts_when_time_goes_back():
    clock = ControlClock()
    assert clock.due(10, DT, None) is None                    # no complete observation yet: no grid
    assert clock.due(10, DT, 7) == 7                          # the grid starts at the observation
    assert clock.due(7 + DT - 1, DT, 0) is None
    assert clock.due(7 + DT + 3, DT, 0) == 7 + DT             # on the grid, whatever the poll's phase
    assert clock.due(7 + 4 * DT + 10, DT, 0) == 7 + 4 * DT    # two missed: the latest one, never served late
    assert clock.due(5, DT, 5) == 5                           # the clock went back (a restarted sim): a new grid


@pytest.fixture(scope="module")
def runtime(tmp_path_factory):
    from preflow_ros.policy_runtime import PolicyRuntime
    from trainer.policy import Policy

    return PolicyRuntime(Policy.load(tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny")), warn=lambda _: None)


def test_sensor_rate_messages_give_one_decision_per_chunk_on_the_control_clock(runtime):
    """Messages every 2 ms and polls every 5 ms for 2 s of a virtual clock: 40 ticks, 8 decisions (h = 5), each
    chunk's points run at its ticks, and a tick that decides waits for a state stamped at the tick."""
    from sim_bridge.episode import EpisodeRunner

    runner = EpisodeRunner(ENV, 0)
    runner.start()
    messages = standard_messages(runner, runner.initial_step())
    loop = ControlLoop(runtime, ObservationAssembler(standard_spec(ENV)))
    runtime.forget_episode()
    ticks = []
    for now in range(0, 2_000_000_000, 1_000_000):           # 1 ms steps
        if now % 2_000_000 == 0:
            for topic, msg in messages.items():
                msg.header.stamp = conversions.ns_to_stamp(now)
                loop.assembler.update(topic, msg, now)
        if now % 5_000_000 == 0:
            tick = loop.tick(now, now, max_age_ns=100_000_000, wait_ns=20_000_000, deciding=True)
            ticks += [tick] if tick is not None else []
    decisions = [t for t in ticks if t.answer is not None]
    assert len(ticks) == 40 and len(decisions) == 8
    assert all(np.diff([t.stamp_ns for t in ticks]) == DT)
    assert all(np.array_equal(t.action, ticks[i - i % 5].answer.sent[i % 5]) for i, t in enumerate(ticks))
    assert all(d.answer.stamp_ns == d.stamp_ns for d in decisions)


def test_a_stale_source_stops_decisions_but_not_the_running_chunk(runtime):
    """The cube pose stops at 0.25 s; with max_observation_age 0.1 s the chunk decided then runs out, the next
    tick that needs a decision has none (counted stale), and nothing covers the ticks after it."""
    from sim_bridge.episode import EpisodeRunner

    runner = EpisodeRunner(ENV, 0)
    runner.start()
    messages = standard_messages(runner, runner.initial_step())
    loop = ControlLoop(runtime, ObservationAssembler(standard_spec(ENV)))
    runtime.forget_episode()
    runtime.counts.clear()
    ticks = []
    for now in range(0, 20 * DT, DT):
        for topic, msg in messages.items():
            if topic != topics.cube_pose(0) or now <= 5 * DT:
                msg.header.stamp = conversions.ns_to_stamp(now)
                loop.assembler.update(topic, msg, now)
        ticks.append(loop.tick(now, now, max_age_ns=2 * DT, wait_ns=0, deciding=True))
    decided = [i for i, t in enumerate(ticks) if t.answer is not None]
    assert decided == [0, 5]
    assert all(t.action is not None for t in ticks[:10]) and all(t.action is None for t in ticks[10:])
    assert ticks[10].unavailable.reason == "stale" and runtime.counts["stale_ticks"] == 10
