"""Real-time episodes replay as they ran. Over DDS, the shipped cube-single policy against the sim bridge in real
time with an emulated inference delay of d = 2 control steps records four short episodes, one node reconfigured
between them through its lifecycle: naive, replace, rtc, and rtc with a motion limit and a watchdog hold (the
bridge frozen mid-episode). `preflow replay` then re-runs every decision with its committed prefix and the holds
in their place through the node's runtime (bit-exact on this machine), and re-runs each episode in simulation by
the schedule the bag shows (the same success in the same number of steps)."""
from __future__ import annotations

import json
import signal

import numpy as np
import pytest
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from ros_helpers import RosGraph
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from preflow_ros.bags.reader import episode_files, read_episode
from preflow_ros.bags.timeline import read_timeline
from preflow_ros.interface import topics
from preflow_ros.lifecycle_client import transition_id

DELAY, DT_MS = 2, 50
NODE = "/policy_node"
# The episodes, in order: what each configure changes. The last one's limit bites the shipped policy's chunk switches
# (it changes a chunk's first point by up to ~1) and its watchdog trips when the bridge is frozen for FREEZE_S.
CASES = {"naive": {"execution": "naive"},
         "replace": {"execution": "replace"},
         "rtc": {"execution": "rtc"},
         "limits and watchdog": {"execution": "rtc", "max_action_change": [0.6], "observation_timeout": 0.3}}
FREEZE_AFTER_CHUNKS = 4


def parameter(name: str, value) -> Parameter:
    if isinstance(value, str):
        v = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
    elif isinstance(value, list):
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=value)
    else:
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(value))
    return Parameter(name=name, value=v)


def reconfigure(g, values: dict) -> None:
    """deactivate, cleanup, set the parameters, configure, activate: what a supervisor does to change them."""
    def change(name: str) -> None:
        current = g.observer.call(GetState, f"{NODE}/get_state").current_state.label
        request = ChangeState.Request()
        request.transition.id = transition_id(name, current)
        assert g.observer.call(ChangeState, f"{NODE}/change_state", request).success, (name, g.log("policy_node"))

    change("deactivate")
    change("cleanup")
    request = SetParameters.Request(parameters=[parameter(k, v) for k, v in values.items()])
    assert all(r.successful for r in g.observer.call(SetParameters, f"{NODE}/set_parameters", request).results)
    change("configure")
    change("activate")


def finished_bags(record) -> list:
    return sorted(p for p in record.glob("episode_*.mcap") if ".incomplete" not in p.name)


def run_episode(g, case: str, record, chunks: list, holds: list) -> None:
    """One episode, until the node's bag of it is finished (the end event and the episode's last steps are in)."""
    p, done = g.observer, len(finished_bags(record))
    if p.ends():  # the bridge waits for ~/reset after the first episode (auto_reset off)
        assert p.call_reset().success
    if case == "limits and watchdog":
        seen = len(chunks)
        assert p.spin_until(lambda: len(chunks) >= seen + FREEZE_AFTER_CHUNKS, 30), g.log("sim_bridge")[-2000:]
        g.procs["sim_bridge"].send_signal(signal.SIGSTOP)  # a hung driver: no observation reaches the node
        try:
            tripped = lambda: any(json.loads(h.data)["reason"] == "watchdog" for h in holds)
            assert p.spin_until(tripped, 5), g.log("policy_node")[-2000:]
        finally:
            g.procs["sim_bridge"].send_signal(signal.SIGCONT)
    assert p.spin_until(lambda: len(finished_bags(record)) > done, 60), g.log("sim_bridge")[-2000:]


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, object]:
    """The four episodes recorded by one policy node, reconfigured between them; case -> its bag."""
    tmp = tmp_path_factory.mktemp("realtime")
    record = tmp / "bags"
    with RosGraph(tmp) as g:
        chunks = g.observer.collect(topics.ACTION_CHUNK, JointTrajectory)
        holds = g.observer.collect(topics.HOLD, String)
        # answers ~75 ms after each observation: between the first and second tick, so d = 2
        g.start("policy_node", record_dir=str(record), inference_delay=DELAY, min_decision_ms=(DELAY - 0.5) * DT_MS,
                **CASES["naive"])
        g.start("sim_bridge", mode="realtime", request_lead=DELAY, episodes=0, auto_reset=False, seed=1)
        assert g.observer.spin_until(lambda: g.observer.events, 90), g.log("sim_bridge")[-2000:]
        for i, (case, values) in enumerate(CASES.items()):
            if i:
                reconfigure(g, {"max_action_change": [], "observation_timeout": -1.0, **values})
            run_episode(g, case, record, chunks, holds)
        assert g.stop("policy_node") == 0 and g.stop("sim_bridge") == 0
    files = episode_files(record)
    assert len(files) == len(CASES), files
    return dict(zip(CASES, files))


@pytest.fixture(scope="module")
def replayed(bags, tmp_path_factory) -> dict[str, dict]:
    """`preflow replay DIR --json`: one report per bag, case -> its report."""
    from preflow_ros.cli import main

    out = tmp_path_factory.mktemp("replay") / "replay.json"
    directory = next(iter(bags.values())).parent
    assert main(["replay", str(directory), "--json", str(out)]) == 0
    return dict(zip(bags, json.loads(out.read_text())["episodes"]))


@pytest.mark.parametrize("case", list(CASES))
def test_every_decision_replays_exactly_with_its_prefix_and_the_holds(bags, replayed, case):
    report = replayed[case]["reproduce"]
    assert report["verdict"] == "exact", (report["first_divergence"], report["notes"])
    assert report["execution"] == CASES[case]["execution"] and report["same_kernels"]
    ep = read_episode(bags[case])
    assert report["decisions"] == len(ep.chunks) >= 8
    if CASES[case]["execution"] == "naive":
        assert not report["committed_recorded"]
        return
    # every decision's prefix was recorded, is what the chunk starts with, and replays bit for bit
    assert report["committed_recorded"] and ep.run["execution"]["name"] == CASES[case]["execution"]
    timeline = read_timeline(ep)
    decisions = [s for s in timeline.sent if not s.is_hold]
    assert all(len(s.committed) == DELAY for s in decisions)
    assert all(np.array_equal(ep.chunks[s.decision][:DELAY].astype(np.float32), s.committed) for s in decisions)
    assert all(r["committed_max_abs_diff"] == 0.0 for r in report["steps"])


def test_the_watchdog_hold_is_in_the_schedule_and_the_limits_bit(bags, replayed):
    ep = read_episode(bags["limits and watchdog"])
    timeline = read_timeline(ep)
    assert "watchdog" in [h.reason for h in timeline.holds], timeline.holds
    assert "/policy/limits" in ep.topics  # the limit changed at least one sent chunk
    # the decision after the watchdog's hold was told the hold's zeros, not the chunk that ran before it: replay
    # reproduces it only by putting the hold where the node sent it
    order = [s.reason if s.is_hold else "decision" for s in timeline.sent]
    after = timeline.sent[order.index("watchdog") + 1:]
    first = next(s for s in after if not s.is_hold)
    assert not first.committed.any(), first.committed
    assert replayed["limits and watchdog"]["reproduce"]["holds"] >= 1


@pytest.mark.parametrize("case", list(CASES))
def test_the_episode_re_runs_by_its_recorded_schedule_to_the_same_outcome(bags, replayed, case):
    outcome = replayed[case]["outcome_check"]
    assert outcome["how"]["followed"] == "schedule", outcome["how"]
    assert outcome["unchanged"], outcome
    assert outcome["how"]["ticks"] == read_episode(bags[case]).outcome["length"]


def rewrite_bag(src, dst, drop_topics=(), drop_run_keys=(), params=None):
    """A copy of `src` without `drop_topics` and with its run record edited: a bag as an older node wrote it."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from preflow_ros.bags.layout import RUN_RECORD, metadata_payload, metadata_record

    with open(src, "rb") as f, open(dst, "wb") as out:
        reader, writer = make_reader(f), Writer(out)
        header, summary = reader.get_header(), reader.get_summary()
        writer.start(header.profile, header.library)
        schemas = {i: writer.register_schema(s.name, s.encoding, s.data) for i, s in summary.schemas.items()}
        channels = {i: writer.register_channel(c.topic, c.message_encoding, schemas[c.schema_id], c.metadata)
                    for i, c in summary.channels.items() if c.topic not in drop_topics}
        for record in reader.iter_metadata():
            payload = metadata_payload(record.metadata)
            if record.name == RUN_RECORD:
                payload = {k: v for k, v in payload.items() if k not in drop_run_keys}
                payload["params"] = {**payload["params"], **(params or {})}
            writer.add_metadata(record.name, metadata_record(payload) if "json" in record.metadata else payload)
        for _, channel, message in reader.iter_messages(log_time_order=True):
            if channel.id in channels:
                writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                                   message.sequence)
        writer.finish()
    return dst


def test_a_bag_from_before_replays_and_says_what_it_cannot_check(bags, tmp_path):
    """The rtc bag as the node wrote it before bags kept the committed prefixes and the strategy: the prefixes are
    rebuilt by the node's rule, with the recorded delay parameter or, without one, from each recorded chunk; and
    without executed_action the episode re-runs on the virtual clock, which the report names."""
    from preflow_ros.replay import replay_policy, reproduce, rerun_outcome

    for params, how in (({}, "d = 2 (the parameter)"), ({"inference_delay": -1}, "d inferred per decision")):
        old = rewrite_bag(bags["rtc"], tmp_path / f"old{len(params)}.mcap", {"/policy/committed"}, {"execution"},
                          params)
        r = reproduce(read_episode(old))
        assert r["verdict"] == "exact" and not r["committed_recorded"] and r["execution"] == "rtc", r["notes"]
        assert any("committed prefix" in n and how in n for n in r["notes"]), r["notes"]
    blind = read_episode(rewrite_bag(bags["rtc"], tmp_path / "blind.mcap", {"/executed_action"}))
    outcome = rerun_outcome(blind, replay_policy(blind, None)[0])
    assert outcome["how"]["followed"] == "virtual clock" and outcome["how"]["execution"] == "rtc"
    assert outcome["how"]["inference_delay"] == DELAY and "executed_action" in outcome["how"]["why"]
