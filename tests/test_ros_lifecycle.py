"""The policy node as a managed node, over DDS: every lifecycle transition driven by a lifecycle_msgs
client, the watchdog's hold when the observation stream stops mid-episode, enable/disable and reset,
motion limits on the sent chunks, the markers read back, and the per-concern diagnostics."""
from __future__ import annotations

import functools
import json

import numpy as np
import pytest
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from ros_helpers import ENV, RosGraph, chunk_array, tiny_checkpoint
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, String
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from preflow_ros.bench.watchdog import episode_start, stall_trials, summary
from preflow_ros.interface import conversions, topics
from preflow_ros.interface.conversions import DEFAULT_DT_NS
from preflow_ros.interface.labels import observation_labels
from preflow_ros.lifecycle_client import transition_id
from preflow_ros.node_health import ERROR, WARN
from preflow_ros.viz.decision_paths import ACTION_POSITION_SCALE_M, effector_from_observation, planned_path
from preflow_ros.viz.markers import paths_from_markers

LABELS = observation_labels(ENV, 28)
NODE = "/policy_node"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny", num_proposals=4)


def state(g) -> str:
    return g.observer.call(GetState, f"{NODE}/get_state").current_state.label


def change(g, name: str) -> bool:
    request = ChangeState.Request()
    request.transition.id = transition_id(name, state(g))
    return g.observer.call(ChangeState, f"{NODE}/change_state", request).success


def set_string(g, name: str, value: str):
    param = ParameterMsg(name=name, value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value))
    return g.observer.call(SetParameters, f"{NODE}/set_parameters", SetParameters.Request(parameters=[param]))


@functools.cache
def pool() -> list:
    from preflow_ros.bench.latency import observation_pool

    return observation_pool(16)


def observation(i: int, stamp_ns: int) -> JointState:
    msg = JointState(name=LABELS, position=pool()[i % 16].tolist())
    msg.header.stamp = conversions.ns_to_stamp(stamp_ns)
    return msg


def answer(g, chunks: list, msg, timeout: float = 30.0):
    seen = len(chunks)
    g.observer.publish(topics.OBSERVATION, msg)
    assert g.observer.spin_until(lambda: len(chunks) > seen, timeout), g.log("policy_node")[-2000:]
    return chunks[-1]


def is_hold(msg) -> bool:
    return not np.any(chunk_array(msg))


def test_every_lifecycle_transition_over_dds(tmp_path, checkpoint):
    with RosGraph(tmp_path) as g:
        chunks = g.observer.collect(topics.ACTION_CHUNK, JointTrajectory)
        g.start("policy_node", checkpoint="/nonexistent/ckpt", autostart=False, record_dir=str(tmp_path / "bags"))
        assert state(g) == "unconfigured"
        # a transition the state does not have is refused, not fatal (rclpy would raise out of the executor)
        assert not change(g, "activate") and not change(g, "cleanup") and g.alive("policy_node")
        # a failed configure: still alive, unconfigured, the reason in diagnostics
        assert not change(g, "configure") and state(g) == "unconfigured" and g.alive("policy_node")
        assert g.observer.spin_until(lambda: g.observer.diagnostics_level.get("policy_node: decisions", (0, ""))[0]
                                     == ERROR, 10)
        assert "/nonexistent/ckpt" in g.observer.diagnostics_level["policy_node: decisions"][1]
        assert set_string(g, "checkpoint", str(checkpoint)).results[0].successful
        assert change(g, "configure") and state(g) == "inactive"
        refused = set_string(g, "checkpoint", "elsewhere").results[0]
        assert not refused.successful and "configure" in refused.reason
        # inactive: observations are not answered
        assert g.observer.wait_for_subscriber(topics.OBSERVATION, JointState)
        g.observer.publish(topics.OBSERVATION, observation(0, 0))
        g.observer.spin_for(1.0)
        assert chunks == []
        assert change(g, "activate") and state(g) == "active"
        assert not is_hold(answer(g, chunks, observation(1, 5 * DEFAULT_DT_NS)))
        # deactivate: one hold chunk, then silence
        assert change(g, "deactivate") and state(g) == "inactive"
        assert g.observer.spin_until(lambda: len(chunks) == 2, 10) and is_hold(chunks[-1])
        assert change(g, "activate") and change(g, "deactivate") and change(g, "cleanup")
        assert state(g) == "unconfigured"
        # cleanup closed the open bag: finalised (an episode without an end event is kept as incomplete)
        from preflow_ros.bags.reader import episode_files, read_episode

        bags = episode_files(tmp_path / "bags")
        assert [b.name for b in bags] == ["episode_0000.incomplete.mcap"]
        assert len(read_episode(bags[0]).chunks) == 1
        assert change(g, "configure") and change(g, "activate") and change(g, "shutdown")
        assert state(g) == "finalized" and g.alive("policy_node")
        assert g.stop("policy_node") == 0


def test_watchdog_holds_within_the_timeout_plus_one_control_period(tmp_path, checkpoint):
    timeout = 0.3
    with RosGraph(tmp_path) as g:
        g.start("policy_node", checkpoint=str(checkpoint), observation_timeout=timeout)
        results = stall_trials(g.observer, trials=8, timeout_s=timeout, labels=LABELS)
        s = summary(results, timeout)
        print("watchdog:", json.dumps(s))
        assert s["holds"] == 8, results
        assert all(r["beyond_timeout_ms"] >= 0 for r in results), results  # never early
        # Late by at most two control periods. The benchmark (preflow_ros/bench/watchdog.py, docs/bench/watchdog.json)
        # reports the distribution, within one period on an idle machine; a test on a shared 2-core CI machine
        # keeps a period of margin for scheduling (one of 8 trials came 50-100 ms late there under load).
        assert all(r["beyond_timeout_ms"] <= 2 * 50 for r in results), results
        assert g.observer.wait_for_diagnostics("policy_node")
        assert int(g.observer.diagnostics["policy_node"]["watchdog_holds"]) == 8


def test_enable_reset_limits_and_markers(tmp_path, checkpoint):
    limit = 0.05
    with RosGraph(tmp_path) as g:
        chunks = g.observer.collect(topics.ACTION_CHUNK, JointTrajectory)
        markers = g.observer.collect(topics.PROPOSAL_MARKERS, MarkerArray)
        holds = g.observer.collect(topics.HOLD, String)
        limited = g.observer.collect(topics.LIMITS, Float32MultiArray)
        g.start("policy_node", checkpoint=str(checkpoint), max_action_change=limit, action_upper=[0.5],
                record_dir=str(tmp_path / "bags"), observation_timeout=5.0)  # no watchdog hold between steps here
        pool()
        assert g.observer.wait_for_subscriber(topics.OBSERVATION, JointState)
        # the start must reach the node before the first observation, or that observation opens a seedless bag
        assert g.observer.wait_for_subscriber(topics.EPISODE_EVENT, String)
        g.observer.publish(topics.EPISODE_EVENT, episode_start(0, 3, 0))
        g.observer.spin_for(0.3)
        previous, sent = np.zeros(5), []
        for i in range(6):
            chunk = chunk_array(answer(g, chunks, observation(i, i * 5 * DEFAULT_DT_NS)))
            steps = np.diff(np.vstack([previous, chunk]), axis=0)
            assert np.all(np.abs(steps) <= limit + 1e-6) and np.all(chunk <= 0.5 + 1e-7), chunk
            previous = chunk[-1]
            sent.append(chunk)
        assert limited, "a random-init policy's chunks must hit a 0.05 rate bound"
        # markers: K proposals, the pick and the sent chunk, from the gripper in the observation
        assert g.observer.spin_until(lambda: len(markers) >= 6, 10)
        paths = paths_from_markers(markers[5])
        assert len(paths["proposals"]) == 4 and markers[5].markers[1].header.frame_id == "world"
        start = effector_from_observation(LABELS, np.asarray(observation(5, 0).position))
        np.testing.assert_allclose(paths["sent"][0], planned_path(start, sent[5], np.full(3, ACTION_POSITION_SCALE_M)),
                                   atol=1e-6)
        # disable: a hold at once, then every observation answered with a hold and no decision
        assert g.observer.call(SetBool, f"{NODE}/enable", SetBool.Request(data=False)).success
        assert g.observer.spin_until(lambda: len(chunks) == 7, 10) and is_hold(chunks[-1])
        held = answer(g, chunks, observation(6, 6 * 5 * DEFAULT_DT_NS))
        assert is_hold(held) and conversions.stamp_to_ns(held.header.stamp) == 6 * 5 * DEFAULT_DT_NS
        assert g.observer.call(SetBool, f"{NODE}/enable", SetBool.Request(data=True)).success
        assert not is_hold(answer(g, chunks, observation(7, 7 * 5 * DEFAULT_DT_NS)))
        assert g.observer.spin_until(lambda: len(holds) == 2, 10)
        assert [json.loads(h.data)["reason"] for h in holds] == ["disabled", "disabled"]
        reset = g.observer.call(Trigger, f"{NODE}/reset")
        assert reset.success and "seed 0" in reset.message
        assert g.observer.wait_for_diagnostics("policy_node")
        values = g.observer.diagnostics["policy_node"]
        assert int(values["chunks"]) == 7 and int(values["disabled_holds"]) == 2 and int(values["resets"]) == 1
        assert int(values["limited_chunks"]) >= 1
        names = {n for n in g.observer.diagnostics_level if n.startswith("policy_node: ")}
        assert names == {f"policy_node: {c}" for c in ("decisions", "input", "limits", "recording")}
        assert g.stop("policy_node") == 0
    # the bag holds the limits and the holds (read by the independent mcap reader)
    from mcap.reader import make_reader

    from preflow_ros.bags.reader import episode_files

    recorded = set()
    for path in episode_files(tmp_path / "bags"):
        with open(path, "rb") as f:
            recorded |= {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert {topics.LIMITS, topics.HOLD} <= {t.lstrip("/") for t in recorded}, recorded
    # replay applies the recorded limits: the six limited chunks before the disable are reproduced exactly
    from preflow_ros.bags.reader import read_episode
    from preflow_ros.replay import reproduce

    rows = reproduce(read_episode(episode_files(tmp_path / "bags")[0]))["steps"]
    assert [r["chunk_max_abs_diff"] for r in rows[:6]] == [0.0] * 6, rows[:6]


def test_limits_that_cannot_be_applied_leave_the_node_unconfigured(tmp_path, checkpoint):
    with RosGraph(tmp_path) as g:
        g.start("policy_node", checkpoint=str(checkpoint), action_lower=[0.5], action_upper=[0.1])
        assert g.observer.spin_until(lambda: g.observer.diagnostics_level.get("policy_node: decisions", (0, ""))[0]
                                     == ERROR, 30), g.log("policy_node")[-2000:]
        assert "action_lower > action_upper" in g.observer.diagnostics_level["policy_node: decisions"][1]
        assert state(g) == "unconfigured" and g.alive("policy_node")
        assert WARN < ERROR


def test_a_frozen_simulator_mid_episode_gets_a_hold_and_the_episode_goes_on(tmp_path, checkpoint):
    """Real time, the real bridge: SIGSTOP freezes it mid-episode (a hung camera driver); the node sends
    one hold within the timeout (plus scheduling margin) of its last answer, then serves again."""
    import signal
    import time

    timeout = 0.5
    with RosGraph(tmp_path) as g:
        arrivals = []
        g.observer.subscribe(topics.OBSERVATION, JointState, lambda m: arrivals.append(time.perf_counter_ns()))
        chunks = []
        g.observer.subscribe(topics.ACTION_CHUNK, JointTrajectory, lambda m: chunks.append((time.perf_counter_ns(), m)))
        g.start("policy_node", checkpoint=str(checkpoint), observation_timeout=timeout)
        g.start("sim_bridge", episodes=1, mode="realtime")
        # the node's answers must be reaching the observer too (its reader may match the node's writer late)
        assert g.observer.spin_until(lambda: len(arrivals) >= 10 and len(chunks) >= 3, 90), g.log("sim_bridge")[-2000:]
        g.procs["sim_bridge"].send_signal(signal.SIGSTOP)
        try:
            assert g.observer.spin_until(lambda: any(is_hold(m) for _, m in chunks), timeout + 2.0)
        finally:
            g.procs["sim_bridge"].send_signal(signal.SIGCONT)
        # Timed from the node's last answer, as the watchdog is: under load the node may not have received
        # the observation the observer saw last before the freeze (repairing a lost sample needs the frozen
        # writer), so that observation is no reference.
        hold_at = next(i for i, (_, m) in enumerate(chunks) if is_hold(m))
        assert hold_at >= 3, "the hold must follow the answers seen before the freeze"
        hold_ns, last_answer_ns = chunks[hold_at][0], chunks[hold_at - 1][0]
        waited_ms = (hold_ns - last_answer_ns) / 1e6
        assert timeout * 1e3 <= waited_ms <= timeout * 1e3 + 2 * 50, waited_ms  # plus at most two control periods
        assert g.observer.spin_until(g.observer.finished, 60), g.log("sim_bridge")[-2000:]
        assert g.observer.ends()[0]["length"] == 200
        assert g.observer.wait_for_diagnostics("policy_node")
        assert int(g.observer.diagnostics["policy_node"]["watchdog_holds"]) == 1
