"""Episode recorder: one rosbag2-compatible MCAP file per episode, crash-safe.

    from preflow_ros.bags.writer import EpisodeRecorder, make_run_meta
    rec = EpisodeRecorder(Path("bags/run"), make_run_meta(checkpoint_path, params))
    rec.start_episode({"episode": 0, "seed": 3, "env": "cube-single-play-singletask-task1-v0"})
    rec.write("observation", joint_state_msg, stamp_ns)     # any rclpy message, relative topic name
    rec.end_episode({"success": True, "return": -12.0, "length": 87})
    rec.close()

File layout (what `ros2 bag info/play`, rosbags, mcap and Foxglove expect from rosbag2's MCAP
plugin): profile `ros2`; one `ros2msg` schema per type with full dependency text; channels named
by absolute topic with `offered_qos_profiles` and `topic_type_hash`; `cdr` messages; zstd chunks
with CRCs; statistics, chunk and message indexes in the summary; a `rosbag2` metadata record
(`serialized_metadata`, bag metadata version 9). PReFlow's own records: `preflow/run` (checkpoint
identity + config + node params), `preflow/episode` (seed, task, ...), `preflow/outcome`, each with
the whole dict under key `json`, mirrored on the `episode/meta` String topic. Every name of this
layout (suffixes, records, topics, the fields they read back into) is in `bags.layout`.

Crash safety: an episode is written to `episode_NNNN.mcap.partial` and renamed to
`episode_NNNN.mcap` only after its summary and footer are on disk (fsync, rename, fsync dir), so
every `.mcap` is complete. The data is flushed to the OS at least every `flush_interval_s`, so a
SIGKILL loses at most that much of the open episode; `recover_partial()` (or
`preflow replay X.mcap.partial --recover`) turns a leftover `.partial` into a valid
`episode_NNNN.incomplete.mcap` whose outcome says `complete: false`. An episode still open at
`close()` is finalised the same way.
"""
from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from pathlib import Path

from preflow_ros.bags import layout as bf
from preflow_ros.bags import ros2msg
from preflow_ros.bags.layout import BagError, metadata_record
from preflow_ros.bags.raw import read_raw
from trainer.atomic import publish

LIBRARY = "preflow_ros.bags.writer (rosbag2-compatible MCAP)"
ROSBAG2_VERSION = 9  # bag metadata version of Jazzy's rosbag2
ROS_DISTRO = "jazzy"

# Offered QoS per relative topic: what the publishers of preflow_ros.interface.topics offer (all RELIABLE; the
# event stream TRANSIENT_LOCAL), so `ros2 bag play` and `preflow replay --publish` offer the same.
def _topic_qos() -> dict[str, dict]:
    from preflow_ros.interface import topics

    qos = {name: ros2msg.qos_dict(depth=depth) for name, depth in topics.DEPTH.items()}
    qos[topics.EPISODE_EVENT] = ros2msg.qos_dict(depth=topics.EVENT_PUBLISHER_DEPTH, durability="transient_local")
    qos[bf.META_TOPIC] = ros2msg.qos_dict(depth=1, durability="transient_local")
    return qos


TOPIC_QOS = _topic_qos()
DEFAULT_QOS = ros2msg.qos_dict(depth=10)


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def make_run_meta(checkpoint: str | Path | None, params: dict | None = None, execution: dict | None = None) -> dict:
    """The `run_meta` a bag needs to reproduce decisions: checkpoint path, sha256 of its
    model.safetensors, its config.json, the node parameters (K, delta, selection, seed, ...), the execution
    strategy the decisions ran under (`trainer.execution.Strategy.describe()`: its rules and RTC's guidance,
    which are code, not parameters) and the machine the decisions ran on (replay tells bit-exact from float
    rounding by it: trainer/machine.py). `checkpoint=None` means the embedded policy. Call it after setting
    torch's thread count."""
    from trainer.checkpoint import read_config, resolve_checkpoint
    from trainer.machine import machine_info
    from trainer.policy import EMBEDDED_POLICY

    path = resolve_checkpoint(checkpoint) if checkpoint else EMBEDDED_POLICY
    meta = {"checkpoint": {"path": str(path.resolve()), "embedded": checkpoint is None,
                           "sha256": sha256_file(path / "model.safetensors"), "config": read_config(path)},
            "params": dict(params or {}), "machine": machine_info()}
    return {**meta, "execution": dict(execution)} if execution else meta


def _absolute(topic: str, namespace: str) -> str:
    if topic.startswith("/"):
        return topic
    return "/" + "/".join(p for p in (namespace.strip("/"), topic) if p)


class _McapEpisodeFile:
    """One open MCAP file: schemas/channels registered on first use, rosbag2 bookkeeping."""

    def __init__(self, path: Path, compression: str, chunk_size: int):
        from mcap.writer import CompressionType, Writer

        self.path = path
        self.stream = open(path, "wb")
        kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        self.writer = Writer(self.stream, chunk_size=chunk_size, compression=kind[compression])
        self.writer.start(profile=bf.PROFILE, library=LIBRARY)
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, tuple[int, str, dict]] = {}  # topic -> (id, type, qos)
        self.counts: dict[str, int] = {}
        self.first_ns: int | None = None
        self.last_ns = 0

    def channel(self, topic: str, type_name: str, qos: dict) -> int:
        if topic not in self.channels:
            if type_name not in self.schemas:
                text = ros2msg.message_definition(type_name).encode()
                self.schemas[type_name] = self.writer.register_schema(type_name, "ros2msg", text)
            metadata = {"offered_qos_profiles": ros2msg.qos_yaml([qos]),
                        "topic_type_hash": ros2msg.type_hash(type_name)}
            cid = self.writer.register_channel(topic, "cdr", self.schemas[type_name], metadata)
            self.channels[topic], self.counts[topic] = (cid, type_name, qos), 0
        elif self.channels[topic][1] != type_name:
            raise BagError(f"topic {topic} was recorded as {self.channels[topic][1]}, now got {type_name}")
        return self.channels[topic][0]

    def add(self, topic: str, type_name: str, qos: dict, data: bytes, stamp_ns: int) -> None:
        cid = self.channel(topic, type_name, qos)
        self.writer.add_message(cid, log_time=stamp_ns, data=data, publish_time=stamp_ns,
                                sequence=self.counts[topic])
        self.counts[topic] += 1
        self.first_ns = stamp_ns if self.first_ns is None else min(self.first_ns, stamp_ns)
        self.last_ns = max(self.last_ns, stamp_ns)

    def rosbag2_metadata(self, final_name: str, custom: dict[str, str]) -> str:
        """`serialized_metadata` as rosbag2's MCAP plugin writes it in `update_metadata`."""
        import yaml

        start = self.first_ns or 0
        duration = self.last_ns - start if self.first_ns is not None else 0
        total = sum(self.counts.values())
        info = {
            "version": ROSBAG2_VERSION, "storage_identifier": "mcap", "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start}, "message_count": total,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t, "type": ty, "serialization_format": "cdr",
                                    "offered_qos_profiles": [qos], "type_description_hash": ros2msg.type_hash(ty)},
                 "message_count": self.counts[t]}
                for t, (_, ty, qos) in self.channels.items()],
            "compression_format": "", "compression_mode": "", "relative_file_paths": [final_name],
            "files": [{"path": final_name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": total}],
            "custom_data": custom, "ros_distro": ROS_DISTRO,
        }
        return yaml.safe_dump(info, default_flow_style=False, sort_keys=False)

    def flush(self) -> None:
        self.writer.flush()  # ends the open chunk, so everything so far is decodable on disk

    def finish(self) -> None:
        self.writer.finish()
        self.stream.flush()
        os.fsync(self.stream.fileno())
        self.stream.close()


class EpisodeRecorder:
    """Writes `<out_dir>/episode_NNNN.mcap`, one per episode; see the module docstring.

    `run_meta` (see `make_run_meta`) is stored in every bag. Thread-safe: ROS callbacks on a
    multi-threaded executor may call `write` concurrently. File numbers continue after the files
    already in `out_dir`, so a restarted node never overwrites an earlier episode.
    """

    def __init__(self, out_dir: str | Path, run_meta: dict, namespace: str = "/", compression: str = "zstd",
                 chunk_size: int = 256 * 1024, flush_interval_s: float = 1.0, qos: dict[str, dict] | None = None):
        if compression not in ("zstd", "lz4", "none"):
            raise BagError(f"compression must be zstd, lz4 or none, got {compression!r}")
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.run_meta = json.loads(json.dumps(run_meta))  # must be JSON: it goes into the bag as text
        self.namespace, self.compression, self.chunk_size = namespace, compression, chunk_size
        self.flush_interval_s = flush_interval_s
        self.qos = {**TOPIC_QOS, **(qos or {})}
        self._lock = threading.Lock()
        self._file: _McapEpisodeFile | None = None
        self._meta: dict = {}
        self._final: Path | None = None
        self._meta_pending = False
        self._last_flush = 0.0
        self._next_index = self._first_free_index()

    def _first_free_index(self) -> int:
        used = [int(p.name[8:12]) for p in self.out_dir.glob("episode_[0-9][0-9][0-9][0-9]*")]
        return max(used, default=-1) + 1

    @property
    def episode_open(self) -> bool:
        return self._file is not None

    def start_episode(self, meta: dict) -> Path:
        """Open the next episode's bag; returns the final `.mcap` path (written as `.partial` until ended)."""
        with self._lock:
            if self._file is not None:
                raise BagError("start_episode called while an episode is open; call end_episode first")
            self._meta = json.loads(json.dumps(meta))
            self._final = self.out_dir / f"episode_{self._next_index:04d}{bf.SUFFIX}"
            self._next_index += 1
            self._file = _McapEpisodeFile(self._final.with_name(self._final.name + bf.PARTIAL_SUFFIX),
                                          self.compression, self.chunk_size)
            # In the data section from the start, so a crashed episode still says what it was.
            self._file.writer.add_metadata(bf.RUN_RECORD, metadata_record(self.run_meta))
            self._file.writer.add_metadata(bf.EPISODE_RECORD, metadata_record(self._meta))
            self._file.flush()
            self._meta_pending, self._last_flush = True, time.monotonic()
            return self._final

    def write(self, topic: str, msg, stamp_ns: int) -> None:
        """Record one rclpy message on `topic` (relative names get the recorder's namespace)."""
        name = ros2msg.type_name(msg)
        data = ros2msg.serialize(msg)
        with self._lock:
            if self._file is None:
                raise BagError(f"write({topic!r}) outside an episode: call start_episode first")
            if self._meta_pending:  # stamped like the episode's first message, so replay timing starts there
                self._write_meta_topic({"kind": "start", "run": self.run_meta, "episode": self._meta}, stamp_ns)
                self._meta_pending = False
            self._add(topic, name, data, int(stamp_ns))
            if time.monotonic() - self._last_flush >= self.flush_interval_s:
                self._file.flush()
                self._last_flush = time.monotonic()

    def _add(self, topic: str, type_name: str, data: bytes, stamp_ns: int) -> None:
        qos = self.qos.get(topic.lstrip("/"), DEFAULT_QOS)
        self._file.add(_absolute(topic, self.namespace), type_name, qos, data, stamp_ns)

    def _write_meta_topic(self, payload: dict, stamp_ns: int) -> None:
        from std_msgs.msg import String

        data = ros2msg.serialize(String(data=json.dumps(payload, sort_keys=True)))
        self._add(bf.META_TOPIC, "std_msgs/msg/String", data, stamp_ns)

    def end_episode(self, outcome: dict) -> Path:
        """Write the outcome and summary, then atomically publish `episode_NNNN.mcap`."""
        with self._lock:
            if self._file is None:
                raise BagError("end_episode called with no open episode")
            return self._finalise({"complete": True, **json.loads(json.dumps(outcome))}, self._final)

    def _finalise(self, outcome: dict, final: Path) -> Path:
        f = self._file
        if not self._meta_pending:  # an episode with messages ends its episode/meta stream too
            self._write_meta_topic({"kind": "end", "outcome": outcome}, f.last_ns)
        self._file = None
        _write_closing_records(f, self.run_meta, self._meta, outcome, final.name)
        f.finish()
        return publish(f.path, final)

    def close(self) -> Path | None:
        """Finish; an episode still open is kept as `episode_NNNN.incomplete.mcap`. Returns its path."""
        with self._lock:
            if self._file is None:
                return None
            final = self._final.with_name(self._final.name[: -len(bf.SUFFIX)] + bf.INCOMPLETE_SUFFIX)
            return self._finalise({"complete": False, "reason": "recorder closed before the episode ended"}, final)

    def __enter__(self) -> "EpisodeRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _write_closing_records(f: _McapEpisodeFile, run: dict, episode: dict, outcome: dict, final_name: str) -> None:
    f.writer.add_metadata(bf.OUTCOME_RECORD, metadata_record(outcome))
    custom = {bf.CUSTOM_EPISODE: json.dumps(episode, sort_keys=True),
              bf.CUSTOM_OUTCOME: json.dumps(outcome, sort_keys=True),
              bf.CUSTOM_SHA256: str(run.get("checkpoint", {}).get("sha256", ""))}
    f.writer.add_metadata(bf.ROSBAG2_RECORD, {bf.ROSBAG2_KEY: f.rosbag2_metadata(final_name, custom)})


def recover_partial(partial: str | Path) -> Path:
    """Rewrite a crashed `episode_NNNN.mcap.partial` into a valid `episode_NNNN.incomplete.mcap`:
    every message in a complete chunk is kept, the outcome says `complete: false`."""
    partial = Path(partial)
    raw = read_raw(partial)
    stem = partial.name[: -len(bf.PARTIAL_SUFFIX)] if partial.name.endswith(bf.PARTIAL_SUFFIX) else partial.name
    if raw.complete and raw.metadata.get(bf.OUTCOME_RECORD, {}).get("complete"):
        # Killed between writing the footer and the rename: the episode is whole, just publish it.
        final = partial.with_name(stem)
        return publish(partial, final)
    base = stem[: -len(bf.SUFFIX)] if stem.endswith(bf.SUFFIX) else stem
    final = partial.with_name(base + bf.INCOMPLETE_SUFFIX)
    tmp = final.with_name(final.name + bf.PARTIAL_SUFFIX)
    f = _McapEpisodeFile(tmp, "zstd", 256 * 1024)
    run = raw.metadata.get(bf.RUN_RECORD, {})
    episode = raw.metadata.get(bf.EPISODE_RECORD, {})
    f.writer.add_metadata(bf.RUN_RECORD, metadata_record(run))
    f.writer.add_metadata(bf.EPISODE_RECORD, metadata_record(episode))
    for m in raw.messages:
        qos = (m.qos or [DEFAULT_QOS])[0]
        f.add(m.topic, m.type_name, qos, m.data, m.log_time_ns)
    outcome = {"complete": False, "reason": f"recovered from {partial.name} after the recorder stopped "
                                            f"mid-episode ({raw.problem or 'no footer'})",
               "messages_recovered": len(raw.messages)}
    _write_closing_records(f, run, episode, outcome, final.name)
    f.finish()
    publish(tmp, final)
    return final


__all__ = ["EpisodeRecorder", "make_run_meta", "recover_partial", "sha256_file", "TOPIC_QOS"]
