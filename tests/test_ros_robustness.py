"""Bad input on every subscribed topic never stops a node; each rejection is counted.
Killing the policy node mid-episode leaves every earlier episode's bag readable.
Real time mode runs an episode at the control rate."""
from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest
from ros_helpers import ENV, RosGraph, tiny_checkpoint
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from preflow_ros.bags.reader import read_episode
from preflow_ros.bags.writer import recover_partial
from preflow_ros.interface import conversions
from preflow_ros.interface.labels import observation_labels

LABELS = observation_labels(ENV, 28)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny")


def observation(values, stamp_ns=10**9, labels=None):
    values = np.asarray(values, dtype=np.float64)
    return conversions.observation_msg(values, LABELS if labels is None else labels, stamp_ns)


def chunk(points, stamp_ns=1):
    msg = JointTrajectory(points=[JointTrajectoryPoint(positions=list(map(float, p))) for p in points])
    msg.header.stamp = conversions.ns_to_stamp(stamp_ns)
    return msg


BAD_OBSERVATIONS = {  # name -> (message, the policy's counter it must raise)
    "wrong size": (observation(np.zeros(27)), "rejected_wrong_size"),
    "huge": (observation(np.zeros(200_000), labels=[]), "rejected_wrong_size"),
    "empty": (observation([], labels=[]), "rejected_empty"),
    "nan": (observation(np.r_[np.zeros(27), np.nan]), "rejected_non_finite"),
    "inf": (observation(np.r_[np.inf, np.zeros(27)]), "rejected_non_finite"),
}
BAD_CHUNKS = {  # name -> (message, the bridge's counter it must raise)
    "wrong size": (chunk(np.zeros((5, 4))), "rejected_wrong_size"),
    "ragged": (chunk([np.zeros(5), np.zeros(3)]), "rejected_wrong_size"),
    "nan": (chunk(np.full((5, 5), np.nan)), "rejected_non_finite"),
    "empty": (chunk([]), "rejected_empty"),
    "huge": (chunk(np.zeros((10_000, 5))), "rejected_too_long"),
    "stale": (chunk(np.zeros((5, 5)), stamp_ns=1), "rejected_stale"),
}
BAD_EVENTS = {
    "not json": (String(data="{not json"), "rejected_bad_json"),
    "not an object": (String(data="[1, 2]"), "rejected_bad_event"),
    "start without a seed": (String(data='{"event": "start", "seed": "seven"}'), "rejected_bad_event"),
    "huge": (String(data="x" * 1_000_000), "rejected_bad_json"),
}


def counter(diag: dict, key: str) -> int:
    return int(diag.get(key, 0))


def test_bad_input_on_every_topic_is_counted_and_never_stops_a_node(tmp_path, checkpoint):
    """Injected while the bridge waits between episodes (auto_reset off), so no bridge observation
    replaces one in the depth-1 queue and every bad message must show up in a counter; then
    ~/reset starts an episode that must run to its end."""
    with RosGraph(tmp_path) as g:
        g.start("policy_node", checkpoint=str(checkpoint), record_dir=str(tmp_path / "bags"))
        g.start("sim_bridge", episodes=0, auto_reset=False, seed=0)
        p = g.observer
        assert p.spin_until(lambda: p.ends(), timeout=90), g.log("sim_bridge")[-2000:]
        for topic, kind in (("observation", JointState), ("action_chunk", JointTrajectory),
                            ("episode/event", String), ("joint_states", JointState), ("reward", Float32)):
            assert p.wait_for_subscriber(topic, kind), topic
        sends = [("observation", m) for m, _ in BAD_OBSERVATIONS.values()]
        sends += [("action_chunk", m) for m, _ in BAD_CHUNKS.values()]
        sends += [("episode/event", m) for m, _ in BAD_EVENTS.values()]
        sends += [("observation", observation(np.zeros(28), labels=["x"] * 28)),     # wrong labels: warned, answered
                  ("joint_states", JointState(name=["a"], position=[float("nan")] * 1000)),  # recorded as is
                  ("reward", Float32(data=float("nan")))]
        for topic, msg in sends:
            p.publish(topic, msg)
            p.spin_for(0.15)  # depth-1 observation queue: give each message its own turn
        assert p.call_reset().success
        assert p.spin_until(lambda: len(p.ends()) >= 2, timeout=90), g.log("sim_bridge")[-2000:]
        assert p.wait_for_diagnostics("policy_node", "sim_bridge")  # counted by now: the reports after it
        assert g.alive("policy_node") and g.alive("sim_bridge")
        policy, bridge = p.diagnostics["policy_node"], p.diagnostics["sim_bridge"]
        assert g.stop("policy_node") == 0 and g.stop("sim_bridge") == 0
        policy_log = g.log("policy_node")

    for table, diag in ((BAD_OBSERVATIONS, policy), (BAD_CHUNKS, bridge), (BAD_EVENTS, policy)):
        for name, (_, key) in table.items():
            assert counter(diag, key) >= 1, (name, key, diag)
    assert counter(policy, "rejected_wrong_size") == 2 and counter(policy, "rejected_non_finite") == 2
    assert counter(bridge, "rejected_wrong_size") == 2
    assert counter(bridge, "rejected_stale") == 2  # the injected one + the answer to the labelled observation
    assert policy_log.count("observation labels differ") == 1
    assert "Traceback" not in policy_log
    assert [e["length"] for e in p.ends()] == [200, 200]


def flushed_since_seen(sizes: dict, path: Path) -> bool:
    """`path` has grown since this first saw it: the recorder flushed messages into it. (A stat, not a
    read: parsing a bag takes about as long as an episode lasts on this machine.)"""
    try:
        size = path.stat().st_size
    except FileNotFoundError:  # not open yet, or renamed to .mcap: not the open episode
        return False
    return size > sizes.setdefault(path, size)


def test_killing_the_policy_node_mid_episode_leaves_earlier_bags_readable(tmp_path, checkpoint):
    bags = tmp_path / "bags"
    with RosGraph(tmp_path) as g:
        # Flushing every 0.1 s: the killed episode has data on disk to recover (it lasts < 1 s here).
        g.start("policy_node", checkpoint=str(checkpoint), record_dir=str(bags), record_flush_period=0.1)
        g.start("sim_bridge", episodes=0, seed=0)
        p = g.observer
        assert p.spin_until(lambda: len(p.ends()) >= 2, timeout=90), g.log("sim_bridge")[-2000:]
        starts = lambda: [e for e in p.events if e["event"] == "start"]  # noqa: E731
        assert p.spin_until(lambda: len(starts()) > len(p.ends()), timeout=30)  # inside an episode
        # Data of the episode the probe saw start is on disk (bag N is episode N: the node recorded all
        # from the first), so the kill is mid-episode and the probe is not behind when it counts ends.
        sizes: dict = {}
        open_bag = lambda: bags / f"episode_{starts()[-1]['episode']:04d}.mcap.partial"  # noqa: E731
        assert p.spin_until(lambda: flushed_since_seen(sizes, open_bag()), timeout=30)
        g.procs["policy_node"].send_signal(signal.SIGKILL)
        assert g.procs["policy_node"].wait(10) == -signal.SIGKILL
        finished = [f for f in bags.iterdir() if f.name.endswith(".mcap")]
        partial = [f for f in bags.iterdir() if f.name.endswith(".mcap.partial")]

        # The bridge outlives its policy; a restarted policy picks the episode up (re-sent observation).
        ends_before = len(p.ends())
        g.start("policy_node", checkpoint=str(checkpoint), record_dir=str(bags))
        assert p.spin_until(lambda: len(p.ends()) > ends_before, timeout=90), g.log("sim_bridge")[-2000:]
        assert g.alive("sim_bridge")

    assert len(finished) >= 2 and len(partial) == 1
    for path in finished:
        ep = read_episode(path)
        assert ep.complete and ep.outcome["length"] == 200 and len(ep.chunks) == 40
    recovered_path = recover_partial(partial[0])
    recovered = read_episode(recovered_path)
    assert not recovered.complete and recovered.outcome["complete"] is False and len(recovered.chunks) > 0
    index = lambda f: int(f.name[8:12])  # noqa: E731  episode_NNNN...
    later = [f for f in bags.glob("episode_*.mcap") if f not in finished and f != recovered_path]
    assert later and all(index(f) > index(partial[0]) for f in later)  # the restarted node overwrote nothing


def test_realtime_mode_runs_an_episode_at_the_control_rate(tmp_path, checkpoint):
    with RosGraph(tmp_path) as g:
        g.start("policy_node", checkpoint=str(checkpoint))
        g.start("sim_bridge", episodes=2, mode="realtime")
        p = g.observer
        assert p.spin_until(lambda: p.events, timeout=90)
        assert p.spin_until(p.finished, timeout=60), g.log("sim_bridge")[-2000:]
        assert p.wait_for_diagnostics("sim_bridge")
        bridge = p.diagnostics["sim_bridge"]
    start, end = p.events[0], p.ends()[0]
    assert end["length"] == 200 and end["stamp_ns"] - start["stamp_ns"] == 200 * 50_000_000
    # Episode 0 starts off the tick phase (from the watchdog); its first tick must still come a full
    # period after the first observation, as every later episode's does, so it holds no more than they do,
    # give or take the one tick a loaded 2-core machine may miss anywhere (seen once in 255-test CI runs).
    assert [e["hold_ticks"] for e in p.ends()][0] <= max(e["hold_ticks"] for e in p.ends()[1:]) + 1
    # A tiny network answers within one 50 ms period nearly always; a loaded 2-core machine may
    # miss a few, which the bridge counts and holds through.
    assert counter(bridge, "chunks_accepted") >= 30
    assert counter(bridge, "hold_ticks") <= 40 and counter(bridge, "late_chunks") <= 40
    assert not any(k.startswith("rejected_") for k in bridge)
