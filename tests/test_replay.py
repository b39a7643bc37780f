"""Episode bags end to end: real policy + env in process, two independent readers, SIGKILL crash
safety, `preflow replay` (exact reproduction, other seed differs, republish over real DDS), and
`.rrd` files that pass `rerun rrd verify` and hold the view (read back with Rerun's chunk reader)."""
from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import bag_helpers as bh
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
HELPERS = Path(bh.__file__)
TINY_TASK = "cube-single-play-singletask-task1-v0"
DECISION_TOPICS = ("/observation", "/action_chunk", "/policy/proposals", "/policy/q_values", "/policy/refinement")
# The rerun CLI of this interpreter's environment (beside it in bin/), not whatever `rerun` PATH finds first: the
# tests pass with the venv not activated, and never run another installation's viewer.
RERUN = str(Path(sys.executable).with_name("rerun"))


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> list[Path]:
    """Two short episodes (at most 60 env steps = 12 decisions; fewer if the policy succeeds first) of the
    embedded policy on cube-single, with K = 8 proposals so the trace has several."""
    return bh.make_bags(tmp_path_factory.mktemp("bags"), episodes=2, seed=3, max_steps=60, num_proposals=8)


def _decisions(path) -> int:
    from preflow_ros.bags.reader import read_episode
    return read_episode(path).obs.shape[0]


def _cli(*args, env=None, timeout=240):
    return subprocess.run([sys.executable, "-m", "preflow_ros.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env)


def test_inprocess_bags_read_by_mcap_and_rosbags(bags):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    path = bags[0]
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        by_topic: dict[str, list] = {}
        for _, channel, message, decoded in reader.iter_decoded_messages():
            by_topic.setdefault(channel.topic, []).append((message.log_time, decoded))
        stats = reader.get_summary().statistics
    assert stats.message_count == sum(len(v) for v in by_topic.values())
    m, steps = len(by_topic["/observation"]), len(by_topic["/reward"])
    assert m == -(-steps // 5) and 0 < steps <= 60 and all(len(by_topic[t]) == m for t in DECISION_TOPICS)
    assert len(by_topic["/joint_states"]) == steps + 1  # + the initial state
    obs_stamps = [o.header.stamp.sec * 10**9 + o.header.stamp.nanosec for _, o in by_topic["/observation"]]
    chunk_stamps = [c.header.stamp.sec * 10**9 + c.header.stamp.nanosec for _, c in by_topic["/action_chunk"]]
    assert chunk_stamps == obs_stamps and np.all(np.diff(obs_stamps) == 5 * 50_000_000)
    chunk = by_topic["/action_chunk"][0][1]
    assert len(chunk.points) == 5 and len(chunk.joint_names) == 5
    assert [p.time_from_start.nanosec for p in chunk.points] == [k * 50_000_000 for k in range(5)]
    proposals = by_topic["/policy/proposals"][0][1]
    assert [(d.label, d.size) for d in proposals.layout.dim] == [("proposal", 8), ("step", 5), ("action", 5)]
    assert by_topic["/policy/q_values"][0][1].layout.dim[0].label.startswith("proposal;selected=")
    assert [(d.label, d.size) for d in by_topic["/policy/refinement"][0][1].layout.dim] == [("step", 5), ("action", 5)]
    assert len(by_topic["/observation"][0][1].position) == 28
    log_times = [t for v in by_topic.values() for t, _ in v]
    assert min(log_times) == stats.message_start_time and max(log_times) == stats.message_end_time

    with AnyReader([path]) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        types = {c.topic: c.msgtype for c in r.connections}
        decoded = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages()]
    assert counts == {t: len(v) for t, v in by_topic.items()} and len(decoded) == stats.message_count
    assert types["/observation"] == types["/joint_states"] == "sensor_msgs/msg/JointState"
    assert types["/reward"] == "std_msgs/msg/Float32" and types["/episode/event"] == "std_msgs/msg/String"


def test_replay_reproduces_recorded_chunks_and_another_seed_differs(bags, tmp_path):
    from preflow_ros.cli import main

    assert main(["replay", str(bags[1]), "--json", str(tmp_path / "same.json")]) == 0
    same = json.loads((tmp_path / "same.json").read_text())["episodes"][0]["reproduce"]
    assert same["exact"] and same["decisions"] == _decisions(bags[1]) > 0 and same["seed"] == 4
    assert same["checkpoint"]["matches_recording"]
    assert all(s["chunk_max_abs_diff"] == 0.0 and s["proposals_max_abs_diff"] == 0.0 for s in same["steps"])
    assert all(s["selected"] == s["recorded_selected"] for s in same["steps"])

    assert main(["replay", str(bags[1]), "--seed", "99", "--json", str(tmp_path / "other.json")]) == 0
    other = json.loads((tmp_path / "other.json").read_text())["episodes"][0]["reproduce"]
    assert not other["exact"] and other["max_abs_diff"] > 0 and other["first_divergence"] == 0


def test_rrd_export_passes_rerun_verify(bags, tmp_path):
    from preflow_ros.cli import main

    out = tmp_path / "episode.rrd"
    assert main(["replay", str(bags[0]), "--no-check", "--rrd", str(out), "--json", str(tmp_path / "r.json")]) == 0
    report = json.loads((tmp_path / "r.json").read_text())["episodes"][0]["rerun"]
    assert report["resim_obs_max_abs_diff"] == 0.0 and report["decisions"] == _decisions(bags[0])  # rebuilt exactly
    verify = subprocess.run([RERUN, "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([RERUN, "rrd", "print", str(out)], capture_output=True, text=True, timeout=120)
    assert "Blueprint" in printed.stdout + printed.stderr  # the layout travels inside the file

    from test_rerun_view import read_rrd

    from preflow_ros.bags.reader import read_episode
    from preflow_ros.viz import rerun_view as rv
    from preflow_ros.viz.rerun_viz import export_episode

    ep, rows = read_episode(bags[0]), read_rrd(out)
    k = ep.proposals.shape[1]
    assert k == 8 and len(rows[f"/{rv.PROPOSALS}"]) == len(ep.chunks)              # one K-path set per decision
    assert all(len(r["LineStrips3D:strips"]) == k for r in rows[f"/{rv.PROPOSALS}"])
    assert {p.rsplit("/", 1)[1] for p in rows if p.startswith(f"/{rv.Q_BARS}/")} == \
        {f"k{i:02d}" for i in range(k)} | {"picked", rv.Q_AXIS_BARS}
    picked = [r["BarChart:abscissa"][0]["buffer"][0] + 0.5 for r in rows[f"/{rv.Q_BARS}/picked"]]
    assert picked == ep.selected.tolist()                                            # the recorded pick is marked
    executed = rows[f"/{rv.EXECUTED}"]                                               # where the gripper went
    assert sum(bool(r.get("LineStrips3D:strips")) for r in executed) == len(ep.chunks)
    assert [r["step"] for r in rows[f"/{rv.DECISION}"]] == list(range(0, 5 * len(ep.chunks), 5))
    assert len([r for r in rows[f"/{rv.RETURN}"] if "step" in r]) == len(ep.rewards)  # one return per env step
    lane = rows[f"/{rv.EPISODE}"][-1]["StateChange:state"][0]
    assert lane.startswith(f"episode {ep.episode['episode']} · seed {ep.policy_seed} ·")

    unseeded = read_episode(bags[0])  # as from a robot without episode events: nothing to re-simulate from
    unseeded.episode = {"task": unseeded.env}
    report = export_episode(unseeded, tmp_path / "unseeded.rrd")
    assert report["decisions"] == _decisions(bags[0]) and "not re-simulated" in report["notes"][0]
    verify = subprocess.run([RERUN, "rrd", "verify", report["rrd"]], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr


def test_sigkill_mid_episode_keeps_finished_bags_and_marks_open_one(tmp_path):
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    from preflow_ros.bags.reader import read_episode
    from preflow_ros.bags.writer import recover_partial

    proc = subprocess.Popen([sys.executable, str(HELPERS), "crash-writer", str(tmp_path)], stdout=subprocess.PIPE,
                            text=True, cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == "WRITING"
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    done, partial = tmp_path / "episode_0000.mcap", tmp_path / "episode_0001.mcap.partial"
    assert done.exists() and partial.exists() and not (tmp_path / "episode_0001.mcap").exists()
    with AnyReader([done]) as r:
        assert r.message_count == 20 * 2 + 2
    finished = read_episode(done)
    assert finished.complete and finished.outcome["success"] is True

    crashed = read_episode(partial)  # readable up to its last flushed chunk, and says it is incomplete
    assert not crashed.complete and crashed.outcome["complete"] is False and len(crashed.obs) > 200
    assert crashed.episode["episode"] == 1

    recovered = recover_partial(partial)
    assert recovered.name == "episode_0001.incomplete.mcap"
    with open(recovered, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count >= 2 * len(crashed.obs)
    with AnyReader([recovered]) as r:
        assert r.message_count >= 2 * len(crashed.obs)
    again = read_episode(recovered)
    assert not again.complete and again.outcome["complete"] is False and "recovered" in again.outcome["reason"]
    np.testing.assert_array_equal(again.obs, crashed.obs)


def test_bad_bags_give_one_clear_error(tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    for target, expected in ((tmp_path / "missing.mcap", "bag not found"), (tmp_path / "junk.mcap", "not a readable")):
        r = _cli("replay", str(target))
        assert r.returncode == 2 and expected in r.stderr and "Traceback" not in r.stderr


def test_republish_reaches_a_plain_rclpy_subscriber(bags, tmp_path):
    from preflow_ros.bags.reader import read_raw
    from preflow_ros.graph.processes import DomainLease, localhost_env

    raw = read_raw(bags[0])
    topics = sorted({m.topic for m in raw.messages})
    types = [next(m.type_name for m in raw.messages if m.topic == t) for t in topics]
    with DomainLease() as lease:
        env = localhost_env(lease.domain_id)
        listener = subprocess.Popen([sys.executable, str(HELPERS), "listen", "--topics", *topics, "--types", *types,
                                     "--count", str(len(raw.messages)), "--out", str(tmp_path / "got.json"),
                                     "--timeout", "90"], stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        try:
            assert listener.stdout.readline().strip() == "READY"
            play = _cli("replay", str(bags[0]), "--no-check", "--publish", "--rate", "4",
                        "--wait-for-subscribers", "20", "--json", str(tmp_path / "play.json"), env=env)
            assert play.returncode == 0, play.stderr
            listener.wait(timeout=120)
        finally:
            listener.kill()
    got = json.loads((tmp_path / "got.json").read_text())
    for topic in topics:
        sent = [m.data for m in raw.messages if m.topic == topic]
        received = [base64.b64decode(g["data"]) for g in got if g["topic"] == topic]
        assert received == sent, topic
    report = json.loads((tmp_path / "play.json").read_text())["episodes"][0]["publish"]
    recorded_s = (raw.messages[-1].log_time_ns - raw.messages[0].log_time_ns) / 1e9
    assert report["wall_s"] == pytest.approx(recorded_s / 4, abs=0.5)  # recorded timing, at --rate 4


def _node_style_logging(view, bag: Path) -> None:
    """What policy_node does with its LiveView: events, one on_decision per chunk, one on_reward per step."""
    from preflow_ros.bags.reader import read_episode
    from trainer.policy import Policy

    ep = read_episode(bag)
    policy = Policy.load(None, num_proposals=8)
    policy.reset(ep.policy_seed)
    view.on_event({"event": "start", "task": ep.env, "episode": 0, "seed": ep.policy_seed,
                   "stamp_ns": int(ep.episode["stamp_ns"]), "dt_ns": 50_000_000})
    for stamp, obs in zip(ep.chunk_stamp_ns, ep.decision_obs()):
        view.on_decision(int(stamp), obs, policy.decide(obs), latency_ms=2.5)
        for _ in range(5):
            view.on_reward(-1.0)
    view.on_event({"event": "end", "episode": 0, "seed": ep.policy_seed, "success": False, "return": -60.0,
                   "length": 60})
    view.close()


def test_node_view_file_mode(bags, tmp_path):
    from test_rerun_view import read_rrd

    from preflow_ros.viz import rerun_view as rv
    from preflow_ros.viz.rerun_viz import open_live_view

    out = tmp_path / "node.rrd"
    _node_style_logging(open_live_view("file", out, task=TINY_TASK), bags[0])
    verify = subprocess.run([RERUN, "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    rows = read_rrd(out)
    for entity in (rv.PROPOSALS, rv.REFINED, f"{rv.Q_BARS}/k07", f"{rv.Q_BARS}/picked", rv.LATENCY, rv.DECISION):
        assert rows[f"/{entity}"], entity
    assert any(p.startswith(f"/{rv.ROBOT}/") for p in rows)
    assert "failure in 60 steps" in rows[f"/{rv.EPISODE}"][-1]["StateChange:state"][0]
    assert open_live_view("off", tmp_path / "off.rrd") is None and not (tmp_path / "off.rrd").exists()


def _default_sigint() -> None:
    """In the child before exec: SIGINT unblocked and at its default, whatever the test process has
    blocked or ignored (blocked and ignored signals survive exec)."""
    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_node_view_live_mode_streams_to_a_localhost_viewer(bags, tmp_path):
    import socket

    from preflow_ros.viz.rerun_viz import open_live_view

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "live.rrd"
    # The viewer binary itself, not the `rerun` Python wrapper: SIGINT must reach the process that saves.
    import rerun_cli

    binary = str(Path(rerun_cli.__file__).with_name("rerun"))
    server = subprocess.Popen([binary, "--bind", "127.0.0.1", "--port", str(port), "--save", str(out)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=_default_sigint)
    try:
        deadline = time.monotonic() + 60  # a loaded machine can take seconds to start it
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline and server.poll() is None, "rerun server did not start"
                time.sleep(0.2)
        _node_style_logging(open_live_view("live", url=f"rerun+http://127.0.0.1:{port}/proxy", task=TINY_TASK),
                            bags[0])
        time.sleep(1.0)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=60)
        except subprocess.TimeoutExpired:  # seen only on an overloaded machine; the streamed data must be on disk
            server.kill()
            server.wait(timeout=10)
    # The server was interrupted, so the stream has no footer; everything before it must load.
    verify = subprocess.run([RERUN, "rrd", "verify", "--check-footers", "false", str(out)], capture_output=True,
                            text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([RERUN, "rrd", "print", "-v", str(out)], capture_output=True, text=True, timeout=120)
    assert "world/plan/selected" in printed.stdout + printed.stderr


def test_recorder_node_records_a_republished_episode(bags, tmp_path):
    """preflow replay --publish -> recorder_node (a real node process) -> the same messages in a new bag."""
    from preflow_ros.bags.reader import read_episode, read_raw
    from preflow_ros.graph.processes import DomainLease, localhost_env

    source = read_raw(bags[0])
    topics = sorted({m.topic for m in source.messages} - {"/episode/meta"})
    out = tmp_path / "recorded"
    with DomainLease() as lease:
        env = localhost_env(lease.domain_id)
        node = subprocess.Popen([sys.executable, "-m", "preflow_ros.recorder_node", "--ros-args", "-p",
                                 f"out_dir:={out}", "-p", "checkpoint:=embedded"], env=env, cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            play = _cli("replay", str(bags[0]), "--no-check", "--publish", "--rate", "4", "--topics", *topics,
                        "--wait-for-subscribers", "30", env=env)
            assert play.returncode == 0, play.stderr
            deadline = time.monotonic() + 30
            while not (out / "episode_0000.mcap").exists() and time.monotonic() < deadline:
                time.sleep(0.2)
        finally:
            node.send_signal(signal.SIGINT)
            log = node.communicate(timeout=60)[0]
    assert (out / "episode_0000.mcap").exists(), log
    recorded = read_raw(out / "episode_0000.mcap")
    for topic in topics:
        assert [m.data for m in recorded.messages if m.topic == topic] == \
               [m.data for m in source.messages if m.topic == topic], topic
    ep = read_episode(out / "episode_0000.mcap")
    assert ep.complete and ep.run["checkpoint"]["embedded"] and ep.policy_seed == 3


def test_committed_sample_bag():
    """bags/sample reads with both readers, holds every documented topic, and replays while it was recorded
    with today's embedded policy: bit-exact where this machine runs the recording machine's kernels, to float
    rounding elsewhere (the sample was recorded on a Xeon with AMX, before bags named their machine)."""
    from rosbags.highlevel import AnyReader

    from preflow_ros.bags.reader import read_episode
    from preflow_ros.bags.writer import sha256_file
    from preflow_ros.replay import ROUNDING_TOLERANCE, replay_policy, reproduce, rerun_outcome
    from trainer.policy import EMBEDDED_POLICY

    sample = sorted((ROOT / "bags" / "sample").glob("episode_*.mcap"))
    assert sample and sum(p.stat().st_size for p in sample) < 400_000
    for path in sample:
        ep = read_episode(path)
        n = ep.obs.shape[0]
        k = ep.run["params"]["num_proposals"] or ep.run["checkpoint"]["config"]["num_proposals"]  # 0 = checkpoint's
        assert ep.complete and ep.obs.shape == (n, 28) and ep.proposals.shape == (n, k, 5, 5) and n > 0
        assert {"/observation", "/action_chunk", "/reward", "/joint_states", "/episode/event"} | \
            {f"/policy/{t}" for t in ("proposals", "q_values", "refinement", "latency")} <= set(ep.topics)
        with AnyReader([path]) as r:
            assert sum(1 for _ in r.messages()) == sum(i.count for i in ep.topics.values())
    if ep.run["checkpoint"]["sha256"] != sha256_file(EMBEDDED_POLICY / "model.safetensors"):
        pytest.skip("the embedded policy changed since the sample was recorded; regenerate bags/sample")
    ep = read_episode(sample[0])
    r = reproduce(ep)
    if r["same_kernels"]:
        assert r["exact"], r["notes"]
    else:
        assert r["verdict"] in ("exact", "matches to float rounding"), (r["max_abs_diff"], r["notes"])
        assert r["max_abs_diff"] <= ROUNDING_TOLERANCE
    # recorded before the node had an execution parameter: replay says what it took instead
    assert r["execution"] == "naive" and any("before the node had an execution parameter" in n for n in r["notes"])
    outcome = rerun_outcome(ep, replay_policy(ep, None)[0])  # by the schedule its executed_action shows
    assert outcome["unchanged"] and outcome["how"] == {"followed": "schedule", "ticks": 30, "hold_ticks": 0}


def test_replay_on_other_kernels_matches_to_rounding(bags, tmp_path):
    """The same bag re-run on another kernel path of this CPU (torch's scalar `default` build path instead of
    AVX2/AVX-512): not the recorded kernels, so replay says so and accepts float rounding, and the episode
    re-run in simulation ends the same way."""
    import torch

    from preflow_ros.bags.reader import read_episode
    from preflow_ros.replay import ROUNDING_TOLERANCE

    if torch.backends.cpu.get_cpu_capability() == "DEFAULT":
        pytest.skip("this CPU already runs torch's default kernels")
    r = subprocess.run([sys.executable, "-m", "preflow_ros.cli", "replay", str(bags[0]), "--json",
                        str(tmp_path / "r.json")], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "ATEN_CPU_CAPABILITY": "default"})
    assert r.returncode == 0, r.stderr[-2000:]
    ep = json.loads((tmp_path / "r.json").read_text())["episodes"][0]
    check = ep["reproduce"]
    assert not check["same_kernels"] and check["machine"]["cpu_capability"] == "DEFAULT"
    assert check["verdict"] in ("exact", "matches to float rounding") and check["max_abs_diff"] <= ROUNDING_TOLERANCE
    assert "other kernels" in r.stdout
    recorded = read_episode(bags[0]).outcome
    assert ep["outcome_check"]["unchanged"] and ep["outcome_check"]["rerun"]["length"] == recorded["length"]


def test_rerun_mcap_importer_decodes_every_message(bags, tmp_path):
    """A third reader: Rerun's own MCAP importer decodes each ros2msg/cdr channel by reflection."""
    import re

    from preflow_ros.bags.reader import read_episode

    out = tmp_path / "imported.rrd"
    check = subprocess.run([RERUN, "mcap", "check", str(bags[0])], capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    conv = subprocess.run([RERUN, "mcap", "convert", "-d", "ros2_reflection", "--disable-raw-fallback", "-o",
                           str(out), str(bags[0])], capture_output=True, text=True, timeout=120)
    assert conv.returncode == 0, conv.stderr
    printed = subprocess.run([RERUN, "rrd", "print", "-v", str(out)], capture_output=True, text=True, timeout=120)
    rows: dict[str, int] = {}
    for n, entity in re.findall(r"with (\d+) rows \([^)]*\) - (/\S+)", printed.stdout + printed.stderr):
        rows[entity] = rows.get(entity, 0) + int(n)
    assert {t: rows.get(t) for t in read_episode(bags[0]).topics} == \
           {t: i.count for t, i in read_episode(bags[0]).topics.items()}


def test_joint_states_name_the_robot_joints(bags):
    from preflow_ros.bags.reader import read_episode

    ep = read_episode(bags[0])
    assert ep.joint_names[:6] == [f"{j}_joint" for j in ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1",
                                                          "wrist_2", "wrist_3")]  # the arm's own names (UR's)
    assert ep.joint_positions.shape == (len(ep.rewards) + 1, len(ep.joint_names))
