"""EpisodeRecorder unit tests: synthetic messages, real mcap/mcap_ros2/rosbags readers, no env, no DDS."""
from __future__ import annotations

import json
from pathlib import Path

import bag_helpers as bh
import numpy as np
import pytest
import yaml

from preflow_ros.bags.layout import BagError
from preflow_ros.bags.writer import EpisodeRecorder

K, H, A, D = 3, 4, 5, 7
RUN_META = {"checkpoint": {"path": "/ckpt", "sha256": "ab" * 32, "config": {"env": "cube-single", "horizon": H}},
            "params": {"num_proposals": K}}


def _write_steps(rec: EpisodeRecorder, steps: int, t0: int = 1_000_000_000) -> dict:
    """Deterministic decision steps; returns what was written, for comparison."""
    rng = np.random.default_rng(0)
    out = {"obs": [], "chunks": [], "proposals": [], "stamps": []}
    for i in range(steps):
        sim_ns, log_ns = i * 250_000_000, t0 + i * 10_000_000
        ob, chunk = rng.normal(size=D), rng.uniform(-1, 1, size=(H, A))
        proposals = rng.normal(size=(K, H, A)).astype(np.float32)
        rec.write("observation", bh.observation_msg(ob, sim_ns), log_ns)
        rec.write("action_chunk", bh.chunk_msg(chunk, sim_ns), log_ns + 1)
        rec.write("policy/proposals", bh.multiarray_msg(proposals, ["proposal", "step", "action"]), log_ns + 1)
        rec.write("policy/q_values", bh.multiarray_msg(np.arange(K), ["proposal"]), log_ns + 1)
        rec.write("policy/refinement", bh.multiarray_msg(np.zeros((H, A)), ["step", "action"]), log_ns + 1)
        rec.write("reward", bh.scalar_msg(-1.0), log_ns + 2)
        for key, value in zip(out, (ob, chunk, proposals, sim_ns)):
            out[key].append(value)
    return out


@pytest.fixture()
def bag(tmp_path) -> tuple[Path, dict]:
    rec = EpisodeRecorder(tmp_path, RUN_META)
    path = rec.start_episode({"episode": 0, "seed": 11, "env": "cube-single"})
    written = _write_steps(rec, 6)
    assert not path.exists() and path.with_name(path.name + ".partial").exists()
    assert rec.end_episode({"success": True, "return": -6.0, "length": 6}) == path
    rec.close()
    return path, written


def test_mcap_reader_sees_rosbag2_layout(bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, written = bag
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary.statistics.message_count == 6 * 6 + 2  # + episode/meta start and end
        assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg"
        js = next(s for s in summary.schemas.values() if s.name == "sensor_msgs/msg/JointState").data.decode()
        assert "MSG: std_msgs/Header" in js and "MSG: builtin_interfaces/Time" in js
        for ch in summary.channels.values():
            assert ch.message_encoding == "cdr" and ch.topic.startswith("/")
            assert yaml.safe_load(ch.metadata["offered_qos_profiles"])[0]["reliability"] == "reliable"
            assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        info = yaml.safe_load(meta["rosbag2"]["serialized_metadata"])
        assert info["version"] == 9 and info["storage_identifier"] == "mcap" and info["message_count"] == 38
        assert json.loads(meta["preflow/run"]["json"]) == RUN_META
        assert json.loads(meta["preflow/episode"]["json"])["seed"] == 11
        assert json.loads(meta["preflow/outcome"]["json"])["complete"] is True
        obs = [(m.log_time, d) for _, c, m, d in reader.iter_decoded_messages(topics=["/observation"])]
    assert [d.header.stamp.nanosec + d.header.stamp.sec * 10**9 for _, d in obs] == written["stamps"]
    np.testing.assert_array_equal(np.array([d.position for _, d in obs]), np.array(written["obs"]))


def test_rosbags_reads_every_message(bag):
    from rosbags.highlevel import AnyReader

    path, written = bag
    with AnyReader([path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types["/action_chunk"] == "trajectory_msgs/msg/JointTrajectory"
        assert types["/policy/proposals"] == "std_msgs/msg/Float32MultiArray"
        chunks = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                  if c.topic == "/action_chunk"]
        every = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
    assert len(every) == 38
    np.testing.assert_array_equal(np.array([[p.positions for p in c.points] for c in chunks]),
                                  np.array(written["chunks"]))


def test_bag_reader_returns_numpy_episode(bag):
    from preflow_ros.bags.reader import read_episode

    path, written = bag
    ep = read_episode(path)
    assert ep.complete and ep.outcome["success"] is True and ep.policy_seed == 11
    assert ep.obs.shape == (6, D) and ep.chunks.shape == (6, H, A) and ep.proposals.shape == (6, K, H, A)
    assert ep.q_values.shape == (6, K) and ep.refinement.shape == (6, H, A) and ep.rewards.shape == (6,)
    np.testing.assert_array_equal(ep.proposals, np.array(written["proposals"]))
    np.testing.assert_array_equal(ep.decision_obs(), np.array(written["obs"]))
    assert ep.chunk_dt == pytest.approx(bh.CONTROL_DT)


def test_serialized_bytes_are_exact_and_deterministic():
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    from preflow_ros.bags.ros2msg import serialize

    msg = JointState(name=["a"], position=[1.0])  # empty velocity/effort: rclpy pads these with heap bytes
    data = serialize(msg)
    assert data == serialize(JointState(name=["a"], position=[1.0])) and len(data) % 4 == 0
    assert deserialize_message(data, JointState) == msg


def test_the_pinned_mcap_ros2_still_encodes_as_the_bags_were_written():
    """ros2msg.serialize calls mcap_ros2's private `_dynamic.serialize_dynamic` (mcap_ros2 has no public encoder
    outside its own Writer), so setup.py pins mcap-ros2-support; an upgrade that moves or changes it fails here,
    by name, before any bag is written differently."""
    import re
    from importlib.metadata import version

    import mcap_ros2._dynamic as dynamic
    from std_msgs.msg import String

    from preflow_ros.bags.ros2msg import serialize

    setup = (Path(__file__).resolve().parents[1] / "setup.py").read_text()
    pinned = re.search(r'"mcap-ros2-support==([^"]+)"', setup)
    assert pinned, "setup.py must pin mcap-ros2-support to an exact version (its private encoder is used)"
    assert version("mcap-ros2-support") == pinned.group(1), "installed mcap-ros2-support is not the pinned one"
    assert callable(getattr(dynamic, "serialize_dynamic", None)), \
        "mcap_ros2._dynamic.serialize_dynamic is gone: preflow_ros/bags/ros2msg.py needs another CDR encoder"
    # CDR little-endian header, uint32 length 3, "hi\0", one zero byte of padding to 4
    assert serialize(String(data="hi")) == b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00\x00"


def test_misuse_and_numbering(tmp_path):
    rec = EpisodeRecorder(tmp_path, RUN_META)
    with pytest.raises(BagError, match="outside an episode"):
        rec.write("reward", bh.scalar_msg(0.0), 1)
    with pytest.raises(BagError, match="no open episode"):
        rec.end_episode({})
    first = rec.start_episode({"episode": 0})
    with pytest.raises(BagError, match="while an episode is open"):
        rec.start_episode({"episode": 1})
    rec.write("reward", bh.scalar_msg(0.0), 1)
    rec.end_episode({"success": False})
    again = EpisodeRecorder(tmp_path, RUN_META)  # a restarted node continues the numbering
    second = again.start_episode({"episode": 0})
    assert first.name == "episode_0000.mcap" and second.name == "episode_0001.mcap"
    left = again.close()  # an open episode at close is kept, clearly marked incomplete
    assert left.name == "episode_0001.incomplete.mcap"

    from preflow_ros.bags.reader import read_episode

    ep = read_episode(left)
    assert not ep.complete and ep.outcome["complete"] is False


def _imported_modules(module: str) -> set[str]:
    """Every module a source file imports, at the top or inside a function."""
    import ast

    import preflow_ros

    tree = ast.parse((Path(preflow_ros.__file__).parent / "bags" / f"{module}.py").read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return names


@pytest.mark.unit
def test_bag_modules_import_no_cycle():
    """bags.layout owns the layout and imports neither side; writer and reader share bags.raw, not each other."""
    import subprocess
    import sys

    bag = {f"preflow_ros.bags.{m}" for m in ("layout", "raw", "reader", "writer")}
    assert not _imported_modules("layout") & bag
    assert not _imported_modules("raw") & (bag - {"preflow_ros.bags.layout"})
    assert "preflow_ros.bags.reader" not in _imported_modules("writer")
    assert "preflow_ros.bags.writer" not in _imported_modules("reader")
    code = ("import sys, preflow_ros.bags.layout; "
            "print(sorted(m for m in sys.modules if m.startswith('preflow_ros.bags.')))")
    alone = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert alone.stdout.strip() == "['preflow_ros.bags.layout']"


@pytest.mark.unit
def test_episode_fields_table_matches_reader():
    """bags.layout.EPISODE_FIELDS is what the reader does: one reader per topic, giving exactly its fields."""
    import dataclasses

    from preflow_ros.bags import layout as bf
    from preflow_ros.bags.reader import TOPIC_READERS, Episode

    assert TOPIC_READERS.keys() == bf.EPISODE_FIELDS.keys()
    for topic, read in TOPIC_READERS.items():
        assert set(read(None, [])) == set(bf.EPISODE_FIELDS[topic]), topic  # an absent topic: empty fields
    table = [f for fields in bf.EPISODE_FIELDS.values() for f in fields] + list(bf.RECORD_FIELDS) + ["path", "topics"]
    assert sorted(table) == sorted(f.name for f in dataclasses.fields(Episode))


@pytest.mark.unit
def test_selected_index_round_trips_through_the_q_values_label(tmp_path):
    """The one way the chosen proposal is stored: the q_values dim label the policy node writes
    (policy_runtime.trace_messages); equal proposals make the arrays alone ambiguous. Bags without the
    label fall back to the legacy reconstruction, which needs distinct proposals."""
    from types import SimpleNamespace

    from preflow_ros.bags.reader import read_episode
    from preflow_ros.interface import topics
    from preflow_ros.policy_runtime import trace_messages

    rng = np.random.default_rng(1)
    chosen = [2, 0, 1, 1, 2]
    for labelled in (True, False):
        rec = EpisodeRecorder(tmp_path / str(labelled), RUN_META)
        path = rec.start_episode({"episode": 0, "seed": 0})
        for i, k in enumerate(chosen):
            proposals = rng.uniform(-1, 1, size=(1 if labelled else K, H, A)).repeat(K if labelled else 1, 0)
            proposals = proposals.astype(np.float32)
            refinement = (0.1 * rng.normal(size=(H, A))).astype(np.float32)
            decision = SimpleNamespace(proposals=proposals, q_values=rng.normal(size=K).astype(np.float32),
                                       selected=k, refinement=refinement)
            rec.write(topics.ACTION_CHUNK, bh.chunk_msg(np.clip(proposals[k] + refinement, -1, 1), i), i)
            for topic, msg in trace_messages(decision).items():
                if topic == topics.Q_VALUES and not labelled:  # as from a recorder that keeps no label
                    msg = bh.multiarray_msg(decision.q_values, ["proposal"])
                rec.write(topic, msg, i)
        rec.end_episode({"success": False})
        ep = read_episode(path)
        assert ep.selected.dtype == np.int64 and ep.selected.tolist() == chosen
    assert topics.selected_from_label(topics.selected_label(7)) == 7 and topics.selected_from_label("proposal") is None
