"""The policy node on a robot's topics, over DDS: an observation spec built from standard messages, the twist
command interface, sim time from the bridge's /clock, freshness, and one decision per chunk at sensor rates.

- `preflow demo --observation-spec standard --command-interface twist` (lockstep, use_sim_time on the node) makes
  the same decisions as the flat vector with the chunk interface, and as in-process evaluation, on the same seeds;
- the real bridge in real time publishes /clock; with use_sim_time the node's max_observation_age holds against
  it, and a source that goes stale stops the decisions and brings the watchdog's hold in time; QoS set by
  parameter on both nodes shows on the graph;
- a best-effort driver's joint_states at 500 Hz connects, and the node decides once per chunk, not per message.
"""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch
import yaml
from geometry_msgs.msg import PoseStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import ENV, RosGraph, tiny_checkpoint
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, String
from test_ros_lifecycle import change, set_string, state
from test_ros_lockstep import RecordingPolicy

from preflow_ros.bags.reader import episode_files, read_episode
from preflow_ros.graph.demo import DemoOptions, serve
from preflow_ros.interface import conversions, topics
from preflow_ros.interface.observation_spec import standard_spec_data
from trainer.evaluation import evaluate
from trainer.policy import Policy

SHIPPED, SEED, EPISODES = "cube-single-task1", 3, 3
DT_S, HORIZON = 0.05, 5


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny")


def demo(out, **robot) -> tuple[dict, list]:
    summary = serve(DemoOptions(episodes=EPISODES, out=str(out), seed=SEED, checkpoint=SHIPPED, rerun=False,
                                timeout=240, **robot))
    assert summary["exit_codes"] == {"policy_node": 0, "sim_bridge": 0}, summary
    return summary, [read_episode(p) for p in episode_files(out / "bags")]


def in_process() -> tuple:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the node decides on one thread
    try:
        policy = RecordingPolicy(Policy.load(SHIPPED))
        return evaluate(policy, ENV, episodes=EPISODES, seed=SEED, progress=False), policy
    finally:
        torch.set_num_threads(threads)


def test_demo_through_standard_topics_and_twists_decides_as_the_flat_vector(tmp_path):
    """Lockstep, the shipped policy (it succeeds, so the outcomes say something), the same seeds three ways."""
    flat, flat_eps = demo(tmp_path / "flat")
    robot, robot_eps = demo(tmp_path / "robot", observation_spec="standard", command_interface="twist")
    expected, recorded = in_process()

    assert robot["successes"] == flat["successes"] == expected.successes and sum(expected.successes) >= 2
    assert robot["lengths"] == flat["lengths"]
    for eps in (flat_eps, robot_eps):
        assert [e.episode["seed"] for e in eps] == [SEED + i for i in range(EPISODES)] and all(e.complete for e in eps)
        # every decision: the same observation in, the same chunk out (bit for bit: the spec rebuilds OGBench's
        # float64 vector exactly, and a twist carries a float32 action exactly)
        assert np.array_equal(np.concatenate([e.obs for e in eps]), np.stack(recorded.obs))
        assert np.array_equal(np.concatenate([e.chunks for e in eps]).astype(np.float32), np.stack(recorded.chunks))
    # what the bridge applied through the twists is each chunk's points, in order
    dt_ns = round(DT_S * 1e9)
    for e in robot_eps:
        executed = {int(t): a for t, a in zip(e.executed_stamp_ns, e.executed)}
        for stamp, chunk in zip(e.chunk_stamp_ns, e.chunks):
            ticks = [t for t in (int(stamp) + k * dt_ns for k in range(len(chunk))) if t in executed]  # ends cut
            assert np.array_equal(np.stack([executed[t] for t in ticks]), chunk[:len(ticks)].astype(np.float64))


def standard_messages(stamp_ns: int) -> dict:
    """The bridge's standard topics for a real state of the env (the first of seed 0), stamped `stamp_ns`."""
    from sim_bridge.episode import EpisodeRunner

    runner = EpisodeRunner(ENV, 0)
    runner.start()
    step, robot = runner.initial_step(), runner.initial_step().robot
    position, quat = robot.cubes[0]
    return {topics.JOINT_STATES: conversions.joint_state_msg(runner.joint_names, step.qpos, step.qvel, stamp_ns),
            topics.EFFECTOR_POSE: conversions.pose_msg(robot.effector_pos, robot.effector_quat, "world", stamp_ns),
            topics.GRIPPER_STATE: conversions.gripper_state_msg(robot.gripper_opening, robot.gripper_contact, stamp_ns),
            topics.cube_pose(0): conversions.pose_msg(position, quat, "world", stamp_ns)}


def publish_like_a_driver(observer, stop, counts: dict, rate_hz: float = 500.0, pose_every: int = 10) -> None:
    """joint_states best effort at `rate_hz` (a thread, paced by the clock), the other topics every `pose_every`
    messages, all stamped with the system time, as a robot's drivers stamp them."""
    messages = standard_messages(0)
    best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
    pubs = {t: observer.node.create_publisher(type(m), t, best_effort if t == topics.JOINT_STATES else 10)
            for t, m in messages.items()}
    start = time.perf_counter()
    while not stop.is_set():
        stamp = conversions.ns_to_stamp(time.time_ns())
        n = counts[topics.JOINT_STATES] = counts.get(topics.JOINT_STATES, 0) + 1
        for topic, msg in messages.items():
            if topic == topics.JOINT_STATES or n % pose_every == 0:
                msg.header.stamp = stamp
                pubs[topic].publish(msg)
        time.sleep(max(0.0, start + n / rate_hz - time.perf_counter()))


def test_joint_states_at_500_hz_best_effort_give_one_decision_per_chunk(tmp_path, checkpoint):
    """Also: a malformed spec leaves the node unconfigured with the reason (fixed by parameter, configured again),
    and a message on a source topic that does not fit is counted and ignored."""
    import threading

    window_s = 5.0
    bad_spec = tmp_path / "bad.yaml"
    bad_spec.write_text("observation:\n  - {topic: joint_states, type: sensor_msgs/msg/Imu}\n")
    with RosGraph(tmp_path) as g:
        decisions = []
        g.observer.subscribe(topics.LATENCY, Float32, lambda m: decisions.append(time.perf_counter()))
        g.start("policy_node", checkpoint=str(checkpoint), observation_spec=str(bad_spec), max_observation_age=0.5)
        level = lambda: g.observer.diagnostics_level.get("policy_node: decisions", (0, ""))  # noqa: E731
        assert g.observer.spin_until(lambda: "observation entry 0" in level()[1], 60), g.log("policy_node")[-2000:]
        assert "type 'sensor_msgs/msg/Imu' is not one of" in level()[1] and state(g) == "unconfigured"
        assert set_string(g, "observation_spec", "standard").results[0].successful
        assert change(g, "configure") and change(g, "activate")

        counts, stop = {}, threading.Event()
        driver = threading.Thread(target=publish_like_a_driver, args=(g.observer, stop, counts), daemon=True)
        assert g.observer.wait_for_subscriber(topics.JOINT_STATES, JointState)
        readers = g.observer.node.get_subscriptions_info_by_topic("/" + topics.JOINT_STATES)
        assert [r.qos_profile.reliability for r in readers] == [ReliabilityPolicy.BEST_EFFORT]  # the default
        driver.start()
        try:
            assert g.observer.spin_until(lambda: len(decisions) >= 3, 60), g.log("policy_node")[-2000:]
            # from half a chunk after a decision: the window's edges lie between decisions, not on one
            start = decisions[-1] + HORIZON * DT_S / 2
            g.observer.spin_until(lambda: time.perf_counter() >= start, 5)
            sent = counts[topics.JOINT_STATES]
            g.observer.spin_for(window_s)
            in_window = sum(start < t <= start + window_s for t in decisions)
            rate = (counts[topics.JOINT_STATES] - sent) / window_s
        finally:
            stop.set()
            driver.join(5)
        assert g.observer.wait_for_diagnostics("policy_node")
        diag = g.observer.diagnostics["policy_node"]
        nan_pose = standard_messages(time.time_ns())[topics.EFFECTOR_POSE]
        nan_pose.pose.position.x = float("nan")
        g.observer.publish(topics.EFFECTOR_POSE, nan_pose)
        assert g.observer.spin_until(lambda: g.observer.diagnostics["policy_node"].get("rejected_non_finite"), 10)
        assert g.alive("policy_node")
    per_chunk = window_s / (HORIZON * DT_S)   # 20 decisions in 5 s at h = 5, 20 Hz
    print(json.dumps({"joint_states_hz": round(rate, 1), "decisions_per_s": in_window / window_s,
                      "expected_per_s": per_chunk / window_s, "stale_ticks": diag.get("stale_ticks", "0")}))
    assert rate >= 400, f"the driver published joint_states at {rate:.0f} Hz only"
    assert abs(in_window - per_chunk) <= 0.1 * per_chunk, (in_window, per_chunk, diag)
    assert not any(k.startswith("rejected_") for k in diag), diag


def test_sim_time_freshness_and_a_stale_source_bring_the_watchdog_hold(tmp_path, checkpoint):
    """The bridge in real time publishes /clock; the node on use_sim_time judges max_observation_age by it (on its
    wall clock every sim stamp would be decades old: no decision at all). The cube pose reaches the node through
    a relay here; when the relay stops, that source goes stale, decisions stop, and the watchdog's hold follows
    its timeout after the last decision, within one control period."""
    timeout = 0.3
    data = standard_spec_data(1)
    for entry in data["observation"]:
        entry["topic"] = entry["topic"].replace(topics.cube_pose(0), "relay/" + topics.cube_pose(0))
    spec = tmp_path / "relayed.yaml"
    spec.write_text(yaml.safe_dump(data))
    with RosGraph(tmp_path) as g:
        relaying, decisions, holds = [True], [], []

        def relay(msg) -> None:
            if relaying[0]:
                g.observer.publish("relay/" + topics.cube_pose(0), msg)

        g.observer.subscribe(topics.cube_pose(0), PoseStamped, relay)
        g.observer.subscribe(topics.LATENCY, Float32, lambda m: decisions.append(time.perf_counter()))
        g.observer.subscribe(topics.HOLD, String, lambda m: holds.append((time.perf_counter(), json.loads(m.data))))
        # QoS by parameter, on both nodes: the node reads gripper/state reliably, the bridge offers effector/pose
        # best effort (which the node's best-effort default takes)
        g.start("policy_node", checkpoint=str(checkpoint), observation_spec=str(spec), command_interface="twist",
                use_sim_time=True, max_observation_age=0.2, observation_timeout=timeout,
                **topics.qos_overrides([topics.GRIPPER_STATE], "subscription", reliability="reliable"))
        g.start("sim_bridge", episodes=1, mode="realtime", command_interface="twist",
                **topics.qos_overrides([topics.EFFECTOR_POSE], "publisher", reliability="best_effort"))
        assert g.observer.spin_until(lambda: len(decisions) >= 8, 90), g.log("policy_node")[-3000:]
        reliability = {(t, kind): {i.qos_profile.reliability for i in info(f"/{t}")}
                       for t in (topics.GRIPPER_STATE, topics.EFFECTOR_POSE) for kind, info in
                       (("sub", g.observer.node.get_subscriptions_info_by_topic),
                        ("pub", g.observer.node.get_publishers_info_by_topic))}
        relaying[0] = False
        assert g.observer.spin_until(lambda: holds, 10), g.log("policy_node")[-3000:]
        g.observer.spin_for(0.5)
        last_decision = max(t for t in decisions if t < holds[0][0])
        assert g.observer.wait_for_diagnostics("policy_node", "sim_bridge")
        policy, bridge = g.observer.diagnostics["policy_node"], g.observer.diagnostics["sim_bridge"]
    waited_ms = (holds[0][0] - last_decision) * 1e3
    print(json.dumps({"last_decision_to_hold_ms": round(waited_ms, 1), "stale_ticks": policy.get("stale_ticks")}))
    assert reliability == {(topics.GRIPPER_STATE, "sub"): {ReliabilityPolicy.RELIABLE},
                           (topics.GRIPPER_STATE, "pub"): {ReliabilityPolicy.RELIABLE},
                           (topics.EFFECTOR_POSE, "sub"): {ReliabilityPolicy.BEST_EFFORT},
                           (topics.EFFECTOR_POSE, "pub"): {ReliabilityPolicy.BEST_EFFORT}}, reliability
    assert [h["reason"] for _, h in holds] == ["watchdog"]
    assert timeout * 1e3 - 10 <= waited_ms <= timeout * 1e3 + DT_S * 1e3, waited_ms
    assert int(policy["stale_ticks"]) >= 1 and int(policy["watchdog_holds"]) == 1
    assert int(bridge["commands_accepted"]) >= 8 * HORIZON // 2  # the twists drove the arm meanwhile
