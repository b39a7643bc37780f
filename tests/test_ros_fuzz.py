"""Bounded fuzzing of the running nodes over DDS (a few thousand messages, about a minute).

Malformed episode events and observations go to a live policy_node, malformed chunks to a live
sim_bridge during an episode; then a clean episode must run to its end, no published chunk may hold
NaN/inf, and both processes must still be alive. The event fields that once killed the node
(string/list stamps, NaN/inf/huge dt, 2**70 seeds) are in the mix; the event topic is
TRANSIENT_LOCAL, so the node also meets the last bad event again when it restarts.
"""
from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from preflow_ros import conversions as cv
from preflow_ros.bag_reader import episode_files, read_episode
from preflow_ros.labels import observation_labels
from ros_helpers import ENV, RosGraph, chunk_array, tiny_checkpoint

LABELS = observation_labels(ENV, 28)
KNOWN_KILLERS = ['{"event": "start", "seed": 1, "stamp_ns": "abc"}', '{"event": "start", "seed": 1, "stamp_ns": [1]}',
                 '{"event": "start", "seed": 1, "dt_ns": NaN}', '{"event": "start", "seed": 1, "dt_ns": Infinity}',
                 '{"event": "start", "seed": 1, "dt_ns": 1e30}', '{"event": "start", "seed": %d}' % 2 ** 70]


def fuzz_events(rng: random.Random, n: int) -> list[String]:
    values = [None, True, -1, 2 ** 70, 1e30, math.nan, math.inf, "abc", [1, 2], {"a": 1}, 0, 50_000_000]
    out = [String(data=s) for s in KNOWN_KILLERS]
    while len(out) < n:
        ev = {"event": rng.choice(["start", "end", "finished", 7])}
        for field in rng.sample(["seed", "stamp_ns", "dt_ns", "episode", "success", "return", "task"], 3):
            ev[field] = rng.choice(values)
        out.append(String(data=json.dumps(ev, allow_nan=True) if rng.random() > 0.05 else "{bad json"))
    return out


def fuzz_observations(rng: np.random.Generator, n: int) -> list[JointState]:
    out = []
    for i in range(n):
        size = int(rng.choice([0, 1, 27, 28, 28, 28, 29, 500]))
        values = rng.standard_normal(size) * 10.0 ** rng.uniform(-3, 38, size)
        if size and rng.random() < 0.2:
            values[rng.integers(size)] = rng.choice([np.nan, np.inf, -np.inf])
        msg = JointState(name=(LABELS if size == 28 else ["x"] * size), position=values.tolist())
        msg.header.stamp = cv.ns_to_stamp(10 ** 12 + i)
        out.append(msg)
    return out


def fuzz_chunks(rng: np.random.Generator, n: int) -> list[JointTrajectory]:
    out = []
    for _ in range(n):
        points, width = int(rng.choice([0, 1, 5, 5, 70])), int(rng.choice([4, 5, 5, 6]))
        values = rng.standard_normal((points, width)) * 10.0 ** rng.uniform(-1, 30)
        if points and rng.random() < 0.3:
            values[0, 0] = np.nan
        msg = JointTrajectory(points=[JointTrajectoryPoint(positions=row.tolist()) for row in values])
        msg.header.stamp = cv.ns_to_stamp(int(rng.integers(0, 10 ** 12)))
        out.append(msg)
    return out


def rejected_enough(policy: dict) -> bool:
    """The policy node has counted the fuzzed events and observations as rejected."""
    events = int(policy.get("rejected_bad_event", 0)) + int(policy.get("rejected_bad_json", 0))
    return events >= 10 and int(policy.get("rejected_out_of_range", 0)) >= 1


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny")


def test_fuzzed_events_observations_and_chunks_never_stop_a_node_or_reach_the_wire_as_nan(tmp_path, checkpoint):
    rng, nrng = random.Random(0), np.random.default_rng(0)
    with RosGraph(tmp_path) as g:
        g.start("policy_node", checkpoint=str(checkpoint), record_dir=str(tmp_path / "bags"))
        p = g.observer
        chunks = p.collect("action_chunk", JointTrajectory, depth=5000)
        assert p.wait_for_subscriber("episode/event", String) and p.wait_for_subscriber("observation", JointState)
        for msg in fuzz_events(rng, 800):
            p.publish("episode/event", msg)
            p.executor.spin_once(timeout_sec=0.0)
        for msg in fuzz_observations(nrng, 1200):
            p.publish("observation", msg)
            p.executor.spin_once(timeout_sec=0.0)
        p.spin_until(lambda: rejected_enough(p.diagnostics.get("policy_node", {})), timeout=30)
        assert g.alive("policy_node"), g.log("policy_node")[-3000:]
        assert rejected_enough(p.diagnostics["policy_node"]), p.diagnostics["policy_node"]

        # The node restarts and meets the last bad event again (TRANSIENT_LOCAL): it must keep serving.
        assert g.stop("policy_node") == 0
        p.events.clear()  # the probe hears its own fuzz too (two are valid "finished"): the bridge's from here on
        p.publish("episode/event", String(data=KNOWN_KILLERS[0]))
        g.start("policy_node", checkpoint=str(checkpoint), record_dir=str(tmp_path / "bags"))
        g.start("sim_bridge", episodes=1, seed=0)
        assert p.wait_for_subscriber("action_chunk", JointTrajectory)
        started = p.spin_until(lambda: any(e["event"] == "start" for e in p.events), timeout=60)
        for msg in fuzz_chunks(nrng, 1200):  # during the episode, at the bridge
            p.publish("action_chunk", msg)
            p.executor.spin_once(timeout_sec=0.0)
        assert p.spin_until(p.finished, timeout=120), g.log("sim_bridge")[-3000:]
        assert p.wait_for_diagnostics("sim_bridge")  # its counts of the fuzzed chunks, after the episode
        assert g.alive("policy_node") and g.alive("sim_bridge")
        bridge = p.diagnostics["sim_bridge"]
        logs = g.log("policy_node") + g.log("sim_bridge")
    assert started
    assert p.ends()[0]["length"] == 200  # the clean episode ran to its end
    assert sum(int(v) for k, v in bridge.items() if k.startswith("rejected_")) >= 100
    assert not any(k.endswith("_errors") for k in bridge), bridge
    # Whatever the probe saw on the wire is finite (the fuzzer's own chunks carry no joint names) ...
    policy_chunks = [c for c in chunks if c.joint_names]
    assert all(np.isfinite(chunk_array(c)).all() for c in policy_chunks)
    # ... and so is every chunk the node recorded as published (its bags miss nothing it sent, unlike
    # a test subscriber on a loaded machine).
    recorded = [read_episode(f) for f in episode_files(tmp_path / "bags")]
    sent = np.concatenate([e.chunks for e in recorded if len(e.chunks)])
    assert len(sent) >= 40 and np.isfinite(sent).all()
    assert "Traceback" not in logs
