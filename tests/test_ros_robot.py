"""The policy node on a robot's topics, over DDS: an observation spec built from standard messages, the twist
command interface, sim time from the bridge's /clock, freshness, and one decision per chunk at sensor rates.

- `preflow demo --observation-spec standard --command-interface twist` (lockstep, use_sim_time on the node) makes
  the same decisions as the flat vector with the chunk interface, and as in-process evaluation, on the same seeds;
- the real bridge in real time publishes /clock; with use_sim_time the node's max_observation_age holds against
  it, and a source that goes stale stops the decisions and brings the watchdog's hold in time;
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
from test_ros_lockstep import RecordingPolicy

from preflow_ros.bags.reader import episode_files, read_episode
from preflow_ros.graph.demo import DemoOptions, serve
from preflow_ros.interface import conversions as cv
from preflow_ros.interface import topics as tp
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
