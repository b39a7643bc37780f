"""Bounded fuzzing of the running nodes over DDS (a few thousand messages, about a minute).

Malformed episode events and observations go to a live policy_node, then lifecycle transitions, enable,
reset and parameter calls at random (`fuzz_node_services`), malformed chunks to a live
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
from ros_helpers import ENV, RosGraph, chunk_array, tiny_checkpoint
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from preflow_ros.bags.reader import episode_files, read_episode
from preflow_ros.interface import conversions
from preflow_ros.interface.labels import observation_labels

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
        msg.header.stamp = conversions.ns_to_stamp(10 ** 12 + i)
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
        msg.header.stamp = conversions.ns_to_stamp(int(rng.integers(0, 10 ** 12)))
        out.append(msg)
    return out


def fuzz_node_services(p, rng: random.Random, nrng: np.random.Generator, n: int) -> str:
    """Lifecycle transitions at random (valid or not in the state, unknown ids and labels), enable and
    reset calls, parameter sets with bad values (NaN or inverted limits, wrong types), each followed by a
    few fuzzed observations. The calls go from a node of their own, destroyed afterwards; returns the
    policy node's state at the end."""
    import rclpy
    from lifecycle_msgs.srv import ChangeState
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import SetBool, Trigger

    values = [ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=[math.nan]),
              ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=[2.0, -2.0]),
              ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=-1.0),
              ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="abc"),
              ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=2 ** 62)]
    names = ["action_lower", "action_upper", "max_action_change", "observation_timeout", "num_proposals",
             "checkpoint", "autostart", "no_such_parameter"]
    node = rclpy.create_node("fuzz_services", context=p.node.context)
    executor = SingleThreadedExecutor(context=p.node.context)
    executor.add_node(node)
    clients = {}

    def call(srv_type, name, request):
        client = clients.setdefault(name, node.create_client(srv_type, name))
        assert client.wait_for_service(timeout_sec=30), name
        future = client.call_async(request)
        executor.spin_until_future_complete(future, timeout_sec=30)
        assert future.done(), f"{name} did not answer"
        return future.result()

    for _ in range(n):
        kind = rng.choice(["transition", "transition", "label", "enable", "reset", "parameter"])
        if kind in ("transition", "label"):
            request = ChangeState.Request()
            if kind == "label":
                request.transition.label = rng.choice(["configure", "activate", "deactivate", "bogus", ""])
            else:
                # not 5-7: shutdown is the end, tested apart
                request.transition.id = rng.choice([1, 2, 3, 4, 3, 1, 0, 99, 255])
            call(ChangeState, "/policy_node/change_state", request)
        elif kind == "enable":
            call(SetBool, "/policy_node/enable", SetBool.Request(data=rng.random() < 0.5))
        elif kind == "reset":
            call(Trigger, "/policy_node/reset", Trigger.Request())
        else:
            param = Parameter(name=rng.choice(names), value=rng.choice(values))
            call(SetParameters, "/policy_node/set_parameters", SetParameters.Request(parameters=[param]))
        for msg in fuzz_observations(nrng, 5):
            p.publish("observation", msg)
            p.executor.spin_once(timeout_sec=0.0)
    from lifecycle_msgs.srv import GetState

    state = call(GetState, "/policy_node/get_state", GetState.Request()).current_state.label
    executor.shutdown()
    node.destroy_node()
    return state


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
        final_state = fuzz_node_services(p, rng, nrng, 150)
        assert g.alive("policy_node"), g.log("policy_node")[-3000:]
        assert final_state in ("unconfigured", "inactive", "active")

        # The node restarts and meets the last bad event again (TRANSIENT_LOCAL): it must keep serving.
        assert g.stop("policy_node") == 0
        p.events.clear()  # the probe hears its own fuzz too (two are valid "finished"): the bridge's from here on
        p.publish("episode/event", String(data=KNOWN_KILLERS[0]))
        # The bridge first, and the probe matched with its event publisher, before a policy makes it start:
        # the event topic keeps only the latest event, so a start published before the match is missed.
        g.start("sim_bridge", episodes=1, seed=0)
        assert p.wait_for_subscriber("action_chunk", JointTrajectory)
        assert p.spin_until(lambda: p.node.count_publishers("episode/event") >= 2, timeout=60)
        g.start("policy_node", checkpoint=str(checkpoint), record_dir=str(tmp_path / "bags"))
        started = p.spin_until(lambda: any(e["event"] == "start" for e in p.events), timeout=60)
        for msg in fuzz_chunks(nrng, 1200):  # during the episode, at the bridge
            p.publish("action_chunk", msg)
            p.executor.spin_once(timeout_sec=0.0)
        assert p.spin_until(p.finished, timeout=120), g.log("sim_bridge")[-3000:]
        assert p.wait_for_diagnostics("sim_bridge")  # its counts of the fuzzed chunks, after the episode
        assert g.alive("policy_node") and g.alive("sim_bridge")
        bridge = p.diagnostics["sim_bridge"]
        logs = g.log("policy_node") + g.log("sim_bridge")
    assert started, logs[-6000:]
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
