"""Read an episode bag back into numpy: observations, chunks, the policy trace, rewards, events, metadata.

    from preflow_ros.bags.reader import read_episode
    ep = read_episode("bags/sample/episode_0000.mcap")
    ep.obs.shape, ep.chunks.shape, ep.proposals.shape     # (N, 28), (M, 5, 5), (M, K, 5, 5)
    ep.decision_obs()                                     # the observation each chunk answered

Decoding uses the bag's own `ros2msg` schemas (mcap + mcap_ros2), so it needs no ROS install.
Which topic fills which field is `bags.layout.EPISODE_FIELDS`; the undecoded level (`read_raw`) is
`bags.raw`. A `.mcap.partial` left by a killed recorder is read up to its last complete chunk and
comes back with `complete=False`; any other damage raises `BagError` with the file name and the reason.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from mcap.records import Schema
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_ros2.decoder import DecoderFactory

from preflow_ros.bags import layout as bf
from preflow_ros.bags.layout import BagError
from preflow_ros.bags.raw import RawBag, RawMessage, read_raw
from preflow_ros.interface import conversions, topics


class Decoder:
    """CDR -> Python objects through mcap_ros2's public decoder factory, built from the bag's schema texts."""

    def __init__(self, schemas: dict[str, str]):
        self.schemas, self._factory, self._fns = schemas, DecoderFactory(), {}

    def _decoder(self, type_name: str):
        if type_name not in self._fns:
            schema = Schema(id=len(self._fns) + 1, name=type_name, encoding=SchemaEncoding.ROS2,
                            data=self.schemas[type_name].encode())
            self._fns[type_name] = self._factory.decoder_for(MessageEncoding.CDR, schema)
        return self._fns[type_name]

    def __call__(self, msg: RawMessage):
        try:
            return self._decoder(msg.type_name)(msg.data)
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
    selected: np.ndarray            # (M,) proposal index the chunk came from (the q_values label)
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


def _multiarray(msg, topic: str) -> np.ndarray:
    """`conversions.array_from_multiarray`, with a layout that does not fit its data as a BagError."""
    try:
        return conversions.array_from_multiarray(msg)[0]
    except ValueError:  # numpy's reshape: the dims' sizes do not multiply to the number of values
        dims, n = [int(d.size) for d in msg.layout.dim], len(msg.data[int(msg.layout.data_offset):])
        raise BagError(f"{topic}: layout {dims} does not match {n} values") from None


def _find(by_topic: dict[str, list[RawMessage]], rel: str) -> list[RawMessage]:
    """Messages of the relative topic `rel` under whatever namespace the bag used."""
    for name, msgs in by_topic.items():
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


def _ns(values) -> np.ndarray:
    return np.asarray(list(values), dtype=np.int64)


def _observation_fields(decode, msgs) -> dict:
    pairs = [(decode(m), m.log_time_ns) for m in msgs]
    return {"obs": _stack([np.asarray(o.position, dtype=np.float64) for o, _ in pairs], (0,), topics.OBSERVATION),
            "obs_names": list(pairs[0][0].name) if pairs else [],
            "obs_stamp_ns": _ns(conversions.stamp_to_ns(o.header.stamp) for o, _ in pairs),
            "obs_log_ns": _ns(t for _, t in pairs)}


def _chunk_fields(decode, msgs) -> dict:
    pairs = [(decode(m), m.log_time_ns) for m in msgs]
    dt = 0.0
    if pairs and len(pairs[0][0].points) > 1:
        t1 = pairs[0][0].points[1].time_from_start
        dt = t1.sec + t1.nanosec * 1e-9
    return {"chunks": _stack([np.asarray([p.positions for p in c.points], dtype=np.float64) for c, _ in pairs],
                             (0, 0), topics.ACTION_CHUNK),
            "action_names": list(pairs[0][0].joint_names) if pairs else [], "chunk_dt": dt,
            "chunk_stamp_ns": _ns(conversions.stamp_to_ns(c.header.stamp) for c, _ in pairs),
            "chunk_log_ns": _ns(t for _, t in pairs)}


def _proposal_fields(decode, msgs) -> dict:
    return {"proposals": _stack([_multiarray(decode(m), m.topic) for m in msgs], (0, 0, 0), topics.PROPOSALS)}


def _labelled_selected(q_msgs) -> np.ndarray | None:
    """Each q_values message's `topics.selected_label` index; None if there are none or one lacks it."""
    out = []
    for q in q_msgs:
        k = topics.selected_from_label(q.layout.dim[0].label if q.layout.dim else "")
        if k is None:
            return None
        out.append(k)
    return np.asarray(out, dtype=np.int64) if out else None


def _q_value_fields(decode, msgs) -> dict:
    """q_values and the proposal each chunk came from (None here when unlabelled: see `_legacy_selected`)."""
    q_msgs = [decode(m) for m in msgs]
    return {"q_values": _stack([_multiarray(q, topics.Q_VALUES) for q in q_msgs], (0,), topics.Q_VALUES),
            "selected": _labelled_selected(q_msgs)}


def _refinement_fields(decode, msgs) -> dict:
    return {"refinement": _stack([_multiarray(decode(m), m.topic) for m in msgs], (0, 0), topics.REFINEMENT)}


def _latency_fields(decode, msgs) -> dict:
    return {"latency": np.asarray([float(decode(m).data) for m in msgs]),
            "latency_log_ns": _ns(m.log_time_ns for m in msgs)}


def _reward_fields(decode, msgs) -> dict:
    return {"rewards": np.asarray([float(decode(m).data) for m in msgs], dtype=np.float64),
            "reward_log_ns": _ns(m.log_time_ns for m in msgs)}


def _joint_fields(decode, msgs) -> dict:
    joints = [(decode(m), m.log_time_ns) for m in msgs]
    return {"joint_names": list(joints[0][0].name) if joints else [],
            "joint_positions": _stack([np.asarray(j.position, dtype=np.float64) for j, _ in joints], (0,),
                                      topics.JOINT_STATES),
            "joint_log_ns": _ns(t for _, t in joints)}


def _executed_fields(decode, msgs) -> dict:
    executed = [decode(m) for m in msgs]
    return {"executed": _stack([np.asarray(e.position, dtype=np.float64) for e in executed], (0,),
                               topics.EXECUTED_ACTION),
            "executed_stamp_ns": _ns(conversions.stamp_to_ns(e.header.stamp) for e in executed)}


def _event_fields(decode, msgs) -> dict:
    events = []
    for m in msgs:
        text = decode(m).data
        try:
            event = json.loads(text)
        except json.JSONDecodeError:
            event = None
        events.append({**(event if isinstance(event, dict) else {"text": text}), "log_ns": m.log_time_ns})
    return {"events": events}


# How each topic of `bags.layout.EPISODE_FIELDS` is decoded: (decode, its messages) -> exactly its fields.
TOPIC_READERS = {topics.OBSERVATION: _observation_fields, topics.ACTION_CHUNK: _chunk_fields,
                 topics.PROPOSALS: _proposal_fields, topics.Q_VALUES: _q_value_fields,
                 topics.REFINEMENT: _refinement_fields, topics.LATENCY: _latency_fields, topics.REWARD: _reward_fields,
                 topics.JOINT_STATES: _joint_fields, topics.EXECUTED_ACTION: _executed_fields,
                 topics.EPISODE_EVENT: _event_fields}


def _legacy_selected(fields: dict, config: dict) -> np.ndarray:
    """LEGACY FALLBACK, only for bags whose q_values carry no `topics.selected_label` (written by other
    tools, or without a trace): the chunk is clip(proposal[k] + refinement), so take the k that
    reproduces it best. Every policy node bag has the label; nothing new should rely on this."""
    proposals, refinement, chunks = fields["proposals"], fields["refinement"], fields["chunks"]
    if not len(chunks) or proposals.shape[0] != chunks.shape[0]:
        return np.zeros((0,), dtype=np.int64)
    recon = np.clip(proposals + refinement[:, None], config.get("action_low", -1.0), config.get("action_high", 1.0))
    return np.abs(recon - chunks[:, None]).reshape(len(chunks), proposals.shape[1], -1).max(-1).argmin(1)


def _metadata_fields(raw: RawBag) -> dict:
    rosbag2 = {}
    if bf.ROSBAG2_KEY in raw.metadata.get(bf.ROSBAG2_RECORD, {}):
        rosbag2 = yaml.safe_load(raw.metadata[bf.ROSBAG2_RECORD][bf.ROSBAG2_KEY]) or {}
    outcome = raw.metadata.get(bf.OUTCOME_RECORD, {"complete": False, "reason": raw.problem or "no outcome record"})
    return {"complete": raw.complete and bool(outcome.get("complete", False)), "outcome": outcome,
            "run": raw.metadata.get(bf.RUN_RECORD, {}), "episode": raw.metadata.get(bf.EPISODE_RECORD, {}),
            "rosbag2": rosbag2}


def read_episode(path: str | Path) -> Episode:
    """Decode one episode bag (`.mcap`, `.incomplete.mcap` or a crashed `.mcap.partial`)."""
    raw = read_raw(path)
    decode = Decoder(raw.schemas)
    by_topic: dict[str, list[RawMessage]] = {}
    for m in raw.messages:
        by_topic.setdefault(m.topic, []).append(m)
    meta = _metadata_fields(raw)
    fields = {}
    for topic, read in TOPIC_READERS.items():
        fields.update(read(decode, _find(by_topic, topic)))
    if fields["selected"] is None:
        fields["selected"] = _legacy_selected(fields, meta["run"].get("checkpoint", {}).get("config", {}))
    infos = {t: TopicInfo(ms[0].type_name, len(ms), ms[0].qos) for t, ms in by_topic.items()}
    return Episode(path=raw.path, topics=infos, **meta, **fields)


def episode_files(path: str | Path) -> list[Path]:
    """A bag file, or every episode bag in a directory, sorted."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.name.endswith((bf.SUFFIX, bf.SUFFIX + bf.PARTIAL_SUFFIX)))
        if not files:
            raise BagError(f"no episode bags (*{bf.SUFFIX}) in {path}")
        return files
    if not path.exists():
        raise BagError(f"bag not found: {path}")
    return [path]


# read_raw, RawBag, RawMessage live in bags.raw; named here too as the reading API's undecoded level.
__all__ = ["Episode", "RawBag", "RawMessage", "read_episode", "read_raw", "episode_files", "TOPIC_READERS"]
