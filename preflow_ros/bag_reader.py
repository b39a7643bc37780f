"""Read an episode bag back into numpy: observations, chunks, the policy trace, rewards, events, metadata.

    from preflow_ros.bag_reader import read_episode
    ep = read_episode("bags/sample/episode_0000.mcap")
    ep.obs.shape, ep.chunks.shape, ep.proposals.shape     # (N, 28), (M, 5, 5), (M, K, 5, 5)
    ep.decision_obs()                                     # the observation each chunk answered

Decoding uses the bag's own `ros2msg` schemas (mcap + mcap_ros2), so it needs no ROS install.
A `.mcap.partial` left by a killed recorder is read up to its last complete chunk and comes back
with `complete=False`; any other damage raises `BagError` with the file name and the reason.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from preflow_ros.bag_writer import META_TOPIC, PARTIAL_SUFFIX, PROFILE, BagError


@dataclass
class RawMessage:
    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    qos: list[dict]


@dataclass
class RawBag:
    path: Path
    schemas: dict[str, str]                 # type name -> ros2msg text
    messages: list[RawMessage]              # in log-time order
    metadata: dict[str, dict]               # record name -> its 'json' payload (or the raw map)
    complete: bool                          # footer read (False for a truncated .partial)
    problem: str | None = None              # why reading stopped early, for partial files


def _read_records(path: Path):
    """Yield MCAP records with CRC checks; the caller decides whether truncation is fatal."""
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        yield from StreamReader(f, validate_crcs=True, record_size_limit=1 << 30).records


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _starts_like_mcap(path: Path) -> bool:
    """True for an MCAP file, or for one cut off before its magic was complete (a kill at open)."""
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    return MCAP_MAGIC.startswith(head)


def read_raw(path: str | Path) -> RawBag:
    """Every message (undecoded), schema and metadata record of one episode file."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import CRCValidationError

    path = Path(path)
    if not path.is_file():
        raise BagError(f"bag not found: {path}")
    schemas, channels, messages, metadata = {}, {}, [], {}
    complete, problem = False, None
    try:
        for rec in _read_records(path):
            if isinstance(rec, Header) and rec.profile != PROFILE:
                raise BagError(f"{path}: MCAP profile is {rec.profile!r}, not a ROS 2 bag ({PROFILE!r})")
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                messages.append(rec)
            elif isinstance(rec, Metadata):
                metadata[rec.name] = _metadata_payload(rec.metadata)
            elif isinstance(rec, Footer):
                complete = True
    except (McapError, CRCValidationError, struct.error, EOFError, ValueError, OSError) as e:
        if isinstance(e, BagError):
            raise
        problem = f"{type(e).__name__}: {e}"
        # A `.partial` may stop anywhere, even before its first message (no schema yet): whatever was
        # read is what it holds. A finished file must be whole, and a partial must at least be MCAP.
        if not path.name.endswith(PARTIAL_SUFFIX) or not _starts_like_mcap(path):
            raise BagError(f"{path} is not a readable MCAP bag (corrupt or truncated: {problem})") from None
    return RawBag(path, {s.name: s.data.decode() for s in schemas.values()},
                  _raw_messages(messages, channels, schemas), metadata, complete, problem)


def _metadata_payload(record: dict[str, str]) -> dict:
    if "json" in record:
        try:
            return json.loads(record["json"])
        except json.JSONDecodeError:
            pass
    return dict(record)


def _raw_messages(messages, channels, schemas) -> list[RawMessage]:
    from preflow_ros.ros2msg import parse_qos

    out = []
    for m in sorted(messages, key=lambda m: m.log_time):  # stable: file order within a timestamp
        ch = channels.get(m.channel_id)
        if ch is None or ch.schema_id not in schemas:
            continue  # a channel record lost with a truncated tail; its messages cannot be decoded
        out.append(RawMessage(ch.topic, schemas[ch.schema_id].name, bytes(m.data), m.log_time, m.publish_time,
                              parse_qos(ch.metadata.get("offered_qos_profiles", ""))))
    return out


class Decoder:
    """CDR -> Python objects through mcap_ros2, built from the bag's schema texts."""

    def __init__(self, schemas: dict[str, str]):
        self.schemas, self._fns = schemas, {}

    def __call__(self, msg: RawMessage):
        fn = self._fns.get(msg.type_name)
        if fn is None:
            from mcap_ros2._dynamic import generate_dynamic

            fn = self._fns[msg.type_name] = generate_dynamic(msg.type_name, self.schemas[msg.type_name])[msg.type_name]
        try:
            return fn(msg.data)
        except Exception as e:  # a CDR payload that does not fit its schema is a corrupt bag
            raise BagError(f"cannot decode a {msg.type_name} message on {msg.topic}: {e}") from None


@dataclass
class TopicInfo:
    type_name: str
    count: int
    qos: list[dict]


@dataclass
class Episode:
    path: Path
    complete: bool
    run: dict
    episode: dict
    outcome: dict
    rosbag2: dict
    topics: dict[str, TopicInfo]
    obs: np.ndarray                 # (N, D) float64, observation.position
    obs_names: list[str]
    obs_stamp_ns: np.ndarray        # (N,) header stamps (sim time)
    obs_log_ns: np.ndarray          # (N,) record times
    chunks: np.ndarray              # (M, h, A) action_chunk points
    action_names: list[str]
    chunk_stamp_ns: np.ndarray      # (M,) header stamp = stamp of the observation answered
    chunk_log_ns: np.ndarray
    chunk_dt: float                 # time_from_start step between points (s)
    proposals: np.ndarray           # (M, K, h, A)
    q_values: np.ndarray            # (M, K)
    refinement: np.ndarray          # (M, h, A)
    selected: np.ndarray            # (M,) proposal index the chunk came from
    latency: np.ndarray             # (L,) policy/latency values
    latency_log_ns: np.ndarray
    rewards: np.ndarray             # (R,)
    reward_log_ns: np.ndarray
    joint_names: list[str]
    joint_positions: np.ndarray     # (J, n)
    joint_log_ns: np.ndarray
    executed: np.ndarray            # (E, A) executed_action: the action applied at each env step
    executed_stamp_ns: np.ndarray   # (E,) stamp of the state each was applied in
    events: list[dict] = field(default_factory=list)   # episode/event JSON, each with 'log_ns'

    @property
    def env(self) -> str | None:
        cfg = self.run.get("checkpoint", {}).get("config", {})
        return self.episode.get("env") or self.episode.get("task") or cfg.get("env")

    @property
    def policy_seed(self) -> int | None:
        """The seed given to `Policy.reset` for this episode (falls back to the env seed)."""
        for key in ("policy_seed", "seed"):
            if self.episode.get(key) is not None:
                return int(self.episode[key])
        return None

    def decision_obs(self) -> np.ndarray:
        """(M, D): for each chunk, the observation with the same header stamp."""
        index = {int(s): i for i, s in enumerate(self.obs_stamp_ns)}
        missing = [int(s) for s in self.chunk_stamp_ns if int(s) not in index]
        if missing:
            raise BagError(f"{self.path}: {len(missing)} action chunks answer no recorded observation "
                           f"(first stamp {missing[0]} ns)")
        return self.obs[[index[int(s)] for s in self.chunk_stamp_ns]] if len(self.chunk_stamp_ns) else \
            np.zeros((0, self.obs.shape[1] if self.obs.ndim == 2 else 0))


    def decision_latency_ms(self) -> np.ndarray:
        """(M,) per-chunk latency: `policy/latency` (ms) when recorded, else observation-in to
        chunk-out on the recorder's clock (the node records both on receive/publish)."""
        if len(self.latency) == len(self.chunks):
            return self.latency.astype(np.float64)
        index = {int(s): i for i, s in enumerate(self.obs_stamp_ns)}
        return np.asarray([(int(t) - int(self.obs_log_ns[index[int(s)]])) / 1e6 if int(s) in index else np.nan
                           for s, t in zip(self.chunk_stamp_ns, self.chunk_log_ns)], dtype=np.float64)


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _multiarray(msg, topic: str) -> np.ndarray:
    dims = [int(d.size) for d in msg.layout.dim]
    data = np.asarray(msg.data, dtype=np.float32)[int(msg.layout.data_offset):]
    if int(np.prod(dims)) != data.size:
        raise BagError(f"{topic}: layout {dims} does not match {data.size} values")
    return data.reshape(dims)


def _find(topics: dict[str, list[RawMessage]], rel: str) -> list[RawMessage]:
    """Messages of the relative topic `rel` under whatever namespace the bag used."""
    for name, msgs in topics.items():
        if name == "/" + rel or name.endswith("/" + rel):
            return msgs
    return []


def _stack(arrays: list[np.ndarray], tail: tuple[int, ...], topic: str) -> np.ndarray:
    if not arrays:
        return np.zeros((0, *tail), dtype=np.float32)
    shapes = {a.shape for a in arrays}
    if len(shapes) > 1:
        raise BagError(f"{topic}: messages of different shapes {sorted(shapes)[:3]} cannot form one array")
    return np.stack(arrays)


def _selected_from_labels(q_msgs) -> np.ndarray | None:
    """The policy node labels the q_values dim `proposal;selected=<k>` (the arrays alone do not say)."""
    out = []
    for msg in q_msgs:
        label = msg.layout.dim[0].label if msg.layout.dim else ""
        _, sep, value = label.partition("selected=")
        if not sep or not value.strip().isdigit():
            return None
        out.append(int(value))
    return np.asarray(out, dtype=np.int64)


def _infer_selected(proposals: np.ndarray, refinement: np.ndarray, chunks: np.ndarray, low: float, high: float):
    """The chunk is clip(proposal[k] + refinement): pick the k that reproduces it best."""
    if not len(chunks) or proposals.shape[0] != chunks.shape[0]:
        return np.zeros((0,), dtype=np.int64)
    recon = np.clip(proposals + refinement[:, None], low, high)
    return np.abs(recon - chunks[:, None]).reshape(len(chunks), proposals.shape[1], -1).max(-1).argmin(1)


def _ns(values) -> np.ndarray:
    return np.asarray(list(values), dtype=np.int64)


def _observation_fields(decode, msgs) -> dict:
    pairs = [(decode(m), m.log_time_ns) for m in msgs]
    return {"obs": _stack([np.asarray(o.position, dtype=np.float64) for o, _ in pairs], (0,), "observation"),
            "obs_names": list(pairs[0][0].name) if pairs else [],
            "obs_stamp_ns": _ns(_stamp_ns(o.header.stamp) for o, _ in pairs), "obs_log_ns": _ns(t for _, t in pairs)}


def _chunk_fields(decode, msgs) -> dict:
    pairs = [(decode(m), m.log_time_ns) for m in msgs]
    dt = 0.0
    if pairs and len(pairs[0][0].points) > 1:
        t1 = pairs[0][0].points[1].time_from_start
        dt = t1.sec + t1.nanosec * 1e-9
    return {"chunks": _stack([np.asarray([p.positions for p in c.points], dtype=np.float64) for c, _ in pairs],
                             (0, 0), "action_chunk"),
            "action_names": list(pairs[0][0].joint_names) if pairs else [], "chunk_dt": dt,
            "chunk_stamp_ns": _ns(_stamp_ns(c.header.stamp) for c, _ in pairs),
            "chunk_log_ns": _ns(t for _, t in pairs)}


def _trace_fields(decode, by_topic, chunks: np.ndarray, config: dict) -> dict:
    """proposals, q_values, refinement, and which proposal each chunk came from."""
    q_msgs = [decode(m) for m in _find(by_topic, "policy/q_values")]
    out = {"proposals": _stack([_multiarray(decode(m), m.topic) for m in _find(by_topic, "policy/proposals")],
                               (0, 0, 0), "policy/proposals"),
           "q_values": _stack([_multiarray(q, "policy/q_values") for q in q_msgs], (0,), "policy/q_values"),
           "refinement": _stack([_multiarray(decode(m), m.topic) for m in _find(by_topic, "policy/refinement")],
                                (0, 0), "policy/refinement")}
    explicit = _find(by_topic, "policy/selected")
    selected = np.asarray([decode(m).data for m in explicit], dtype=np.int64) if explicit else \
        (_selected_from_labels(q_msgs) if q_msgs else None)
    if selected is None:
        selected = _infer_selected(out["proposals"], out["refinement"], chunks, config.get("action_low", -1.0),
                                   config.get("action_high", 1.0))
    latency = _find(by_topic, "policy/latency")
    return {**out, "selected": selected, "latency": np.asarray([float(decode(m).data) for m in latency]),
            "latency_log_ns": _ns(m.log_time_ns for m in latency)}


def _step_fields(decode, by_topic) -> dict:
    rewards = _find(by_topic, "reward")
    joints = [(decode(m), m.log_time_ns) for m in _find(by_topic, "joint_states")]
    executed = [decode(m) for m in _find(by_topic, "executed_action")]
    return {"rewards": np.asarray([float(decode(m).data) for m in rewards], dtype=np.float64),
            "reward_log_ns": _ns(m.log_time_ns for m in rewards),
            "joint_names": list(joints[0][0].name) if joints else [],
            "joint_positions": _stack([np.asarray(j.position, dtype=np.float64) for j, _ in joints], (0,),
                                      "joint_states"),
            "joint_log_ns": _ns(t for _, t in joints),
            "executed": _stack([np.asarray(e.position, dtype=np.float64) for e in executed], (0,), "executed_action"),
            "executed_stamp_ns": _ns(_stamp_ns(e.header.stamp) for e in executed)}


def _events(decode, msgs) -> list[dict]:
    events = []
    for m in msgs:
        text = decode(m).data
        try:
            event = json.loads(text)
        except json.JSONDecodeError:
            event = None
        events.append({**(event if isinstance(event, dict) else {"text": text}), "log_ns": m.log_time_ns})
    return events


def _metadata_fields(raw: RawBag) -> dict:
    rosbag2 = {}
    if "serialized_metadata" in raw.metadata.get("rosbag2", {}):
        import yaml

        rosbag2 = yaml.safe_load(raw.metadata["rosbag2"]["serialized_metadata"]) or {}
    outcome = raw.metadata.get("preflow/outcome", {"complete": False, "reason": raw.problem or "no outcome record"})
    return {"complete": raw.complete and bool(outcome.get("complete", False)), "outcome": outcome,
            "run": raw.metadata.get("preflow/run", {}), "episode": raw.metadata.get("preflow/episode", {}),
            "rosbag2": rosbag2}


def read_episode(path: str | Path) -> Episode:
    """Decode one episode bag (`.mcap`, `.incomplete.mcap` or a crashed `.mcap.partial`)."""
    raw = read_raw(path)
    decode = Decoder(raw.schemas)
    by_topic: dict[str, list[RawMessage]] = {}
    for m in raw.messages:
        by_topic.setdefault(m.topic, []).append(m)
    meta = _metadata_fields(raw)
    chunks = _chunk_fields(decode, _find(by_topic, "action_chunk"))
    config = meta["run"].get("checkpoint", {}).get("config", {})
    topics = {t: TopicInfo(ms[0].type_name, len(ms), ms[0].qos) for t, ms in by_topic.items()}
    events = _events(decode, _find(by_topic, "episode/event"))
    return Episode(path=raw.path, topics=topics, events=events, **meta, **chunks,
                   **_observation_fields(decode, _find(by_topic, "observation")),
                   **_trace_fields(decode, by_topic, chunks["chunks"], config), **_step_fields(decode, by_topic))


def episode_files(path: str | Path) -> list[Path]:
    """A bag file, or every episode bag in a directory, sorted."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.name.endswith((".mcap", ".mcap" + PARTIAL_SUFFIX)))
        if not files:
            raise BagError(f"no episode bags (*.mcap) in {path}")
        return files
    if not path.exists():
        raise BagError(f"bag not found: {path}")
    return [path]


__all__ = ["Episode", "RawBag", "RawMessage", "read_episode", "read_raw", "episode_files", "META_TOPIC"]
