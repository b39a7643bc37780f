"""The observation spec: which topics and fields build the policy's observation vector, in order.

A spec is a YAML file (the policy node's `observation_spec` parameter, docs/ros.md#on-your-robot):

    observation:                      # in order: each entry appends its values to the vector
      - topic: joint_states
        type: sensor_msgs/msg/JointState
        field: position               # position | velocity | effort
        joints: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint]
      - topic: effector/pose
        type: geometry_msgs/msg/PoseStamped
        fields: [position.x, position.y, position.z, yaw_cos, yaw_sin]
        offset: [0.425, 0.0, 0.0, 0.0, 0.0]   # value = (field - offset) * scale
        scale: [10, 10, 10, 1, 1]             # one number for all, or one per value
      - topic: tactile
        type: std_msgs/msg/Float64MultiArray
        slice: [0, 4]                 # data[0:4]
    effector_pose: effector/pose      # the `pose` command interface's current pose (a PoseStamped entry's topic)
    action_scale: [0.05, 0.05, 0.05, 0.3, 1.0]   # twist / pose: metres, radians, gripper opening per unit action
    joint_command:                    # the `joint_trajectory` interface: action dimension i -> joints[i]
      topic: joint_states             # the current positions (a JointState entry's topic)
      joints: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint]
      scale: 0.1                      # radians per unit action
      relative: true                  # target = current + scale * action (false: offset + scale * action)

Message kinds and their fields: JointState by joint name (position, velocity, effort), PoseStamped
(`position.*`, `orientation.*`, and `yaw_cos`/`yaw_sin`: the yaw about the frame's z axis, derived from the
orientation), TwistStamped (`linear.*`, `angular.*`), Float64MultiArray by slice. A stamped message is as
old as its header stamp; a Float64MultiArray, which has none, as old as its arrival on the node's clock.

`flat` (the default) is not a file: the whole vector in one sensor_msgs/JointState on `observation`, read by
position and answered one message at a time (the sim bridge's lockstep protocol, policy_runtime.parse).
`standard` is `standard_spec`: the sim bridge's own standard topics, with OGBench's scalings, so that it
rebuilds bit for bit the vector the flat path carries (tests/test_observation_spec.py).

Parsing and validation raise `SpecError` with one line naming the entry; a message on a topic that does not
fit its entries raises `MessageRejected` (counted by the node, never acted on). Pure: no node, no rclpy.init.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from preflow_ros.interface import topics
from preflow_ros.interface.conversions import MessageRejected, stamp_to_ns
from preflow_ros.interface.labels import UR5E_JOINTS, num_cubes
from trainer.errors import UserError

FLAT, STANDARD = "flat", "standard"
# The message kinds a source may have, and the names a spec may give them (package/msg/Type or package/Type).
MESSAGE_TYPES = {"JointState": "sensor_msgs/msg/JointState", "PoseStamped": "geometry_msgs/msg/PoseStamped",
                 "TwistStamped": "geometry_msgs/msg/TwistStamped",
                 "Float64MultiArray": "std_msgs/msg/Float64MultiArray"}
KINDS = {name: kind for kind, full in MESSAGE_TYPES.items() for name in (full, full.replace("/msg/", "/"))}
JOINT_FIELDS = ("position", "velocity", "effort")
POSE_FIELDS = tuple(f"position.{c}" for c in "xyz") + tuple(f"orientation.{c}" for c in "xyzw") + ("yaw_cos",
                                                                                                    "yaw_sin")
TWIST_FIELDS = tuple(f"{part}.{c}" for part in ("linear", "angular") for c in "xyz")
ENTRY_KEYS = {"topic", "type", "field", "joints", "fields", "slice", "scale", "offset"}
SPEC_KEYS = {"observation", "effector_pose", "action_scale", "joint_command"}
# OGBench manipulation's action_range (ManipSpaceEnv): metres for x, y, z, radians for yaw, and the
# gripper opening (0 closed .. 1 open) per unit of normalised action.
OGBENCH_ACTION_SCALE = (0.05, 0.05, 0.05, 0.3, 1.0)


class SpecError(UserError, ValueError):
    """An observation spec that cannot be used: a configure failure with this one-line reason."""


@dataclass(frozen=True)
class Entry:
    """One run of values of one topic: `names` are joint names, field paths, or `[i]` array indices."""

    topic: str
    kind: str
    names: tuple[str, ...]
    joint_field: str = ""                  # JointState: position | velocity | effort
    start: int = 0                         # Float64MultiArray: data[start:start + size]
    offset: np.ndarray = field(default_factory=lambda: np.zeros(1))
    scale: np.ndarray = field(default_factory=lambda: np.ones(1))

    @property
    def size(self) -> int:
        return len(self.names)


@dataclass(frozen=True)
class JointCommand:
    """The joint_trajectory interface's mapping: action dimension i drives joints[i]."""

    topic: str
    joints: tuple[str, ...]
    scale: np.ndarray
    offset: np.ndarray
    relative: bool


@dataclass(frozen=True)
class ObservationSpec:
    name: str
    entries: tuple[Entry, ...]
    effector_pose: str | None = None
    action_scale: tuple[float, ...] = OGBENCH_ACTION_SCALE
    joint_command: JointCommand | None = None

    @property
    def size(self) -> int:
        return sum(e.size for e in self.entries)

    @property
    def sources(self) -> dict[str, str]:
        """topic -> message kind (a key of MESSAGE_TYPES), in the order the topics first appear."""
        return {e.topic: e.kind for e in self.entries}

    def check_size(self, obs_dim: int) -> None:
        if self.size != obs_dim:
            sizes = ", ".join(f"{e.topic}:{e.size}" for e in self.entries)
            raise SpecError(f"observation_spec {self.name}: builds {self.size} values, the checkpoint's observation "
                            f"has {obs_dim} ({sizes})")


# ---- parsing ----
def _numbers(where: str, key: str, value, size: int, default: float) -> np.ndarray:
    """One number for every value, or exactly `size` numbers; finite."""
    if value is None:
        return np.full(size, default, dtype=np.float64)
    values = value if isinstance(value, list) else [value]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise SpecError(f"{where}: {key} must be a number or a list of numbers, got {value!r}")
    if len(values) == 1:
        values = values * size
    if len(values) != size:
        raise SpecError(f"{where}: {key} has {len(values)} values for {size} fields; give 1 or {size}")
    out = np.asarray(values, dtype=np.float64)
    if not np.isfinite(out).all():
        raise SpecError(f"{where}: {key} must be finite, got {value!r}")
    return out


def _names(where: str, key: str, value, allowed: tuple[str, ...] | None = None) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
        raise SpecError(f"{where}: {key} must be a non-empty list of names")
    if allowed is not None and (bad := [v for v in value if v not in allowed]):
        raise SpecError(f"{where}: unknown field(s) {bad}; {key} are {', '.join(allowed)}")
    return tuple(value)


def _entry_names(where: str, kind: str, raw: dict) -> tuple[tuple[str, ...], str, int]:
    """(names, joint field, array start) of one entry, by its kind."""
    if kind == "JointState":
        if raw.get("field") not in JOINT_FIELDS:
            raise SpecError(f"{where}: JointState needs field: one of {', '.join(JOINT_FIELDS)}")
        return _names(where, "joints", raw.get("joints")), raw["field"], 0
    if kind in ("PoseStamped", "TwistStamped"):
        allowed = POSE_FIELDS if kind == "PoseStamped" else TWIST_FIELDS
        return _names(where, "fields", raw.get("fields"), allowed), "", 0
    bounds = raw.get("slice")
    if not (isinstance(bounds, list) and len(bounds) == 2 and all(type(b) is int for b in bounds)
            and 0 <= bounds[0] < bounds[1]):
        raise SpecError(f"{where}: Float64MultiArray needs slice: [start, stop] with 0 <= start < stop")
    return tuple(f"[{i}]" for i in range(*bounds)), "", bounds[0]


def parse_entry(index: int, raw) -> Entry:
    where = f"observation entry {index}"
    if not isinstance(raw, dict):
        raise SpecError(f"{where}: must be a mapping with topic and type, got {raw!r:.60}")
    if unknown := sorted(set(raw) - ENTRY_KEYS):
        raise SpecError(f"{where}: unknown key(s) {unknown}; entries take {', '.join(sorted(ENTRY_KEYS))}")
    topic, kind = raw.get("topic"), KINDS.get(raw.get("type"))
    if not isinstance(topic, str) or not topic:
        raise SpecError(f"{where}: topic must be a topic name")
    where = f"{where} ({topic})"
    if kind is None:
        raise SpecError(f"{where}: type {raw.get('type')!r} is not one of "
                        f"{', '.join(k for k in KINDS if '/msg/' in k)}")
    names, joint_field, start = _entry_names(where, kind, raw)
    return Entry(topic, kind, names, joint_field, start, _numbers(where, "offset", raw.get("offset"), len(names), 0.0),
                 _numbers(where, "scale", raw.get("scale"), len(names), 1.0))


def _joint_command(raw, kinds: dict[str, str]) -> JointCommand | None:
    if raw is None:
        return None
    where = "joint_command"
    if not isinstance(raw, dict) or kinds.get(raw.get("topic")) != "JointState":
        raise SpecError(f"{where}: needs topic: a JointState topic of the observation, and joints")
    joints = _names(where, "joints", raw.get("joints"))
    relative = raw.get("relative", True)
    if not isinstance(relative, bool):
        raise SpecError(f"{where}: relative must be true or false")
    return JointCommand(raw["topic"], joints, _numbers(where, "scale", raw.get("scale"), len(joints), 1.0),
                        _numbers(where, "offset", raw.get("offset"), len(joints), 0.0), relative)


def parse_spec(data, name: str) -> ObservationSpec:
    """A spec from its YAML content (a mapping); SpecError names the first problem."""
    if not isinstance(data, dict) or not isinstance(data.get("observation"), list) or not data["observation"]:
        raise SpecError(f"observation_spec {name}: needs a non-empty `observation:` list of entries")
    if unknown := sorted(set(data) - SPEC_KEYS):
        raise SpecError(f"observation_spec {name}: unknown key(s) {unknown}; a spec has {', '.join(sorted(SPEC_KEYS))}")
    try:
        entries = tuple(parse_entry(i, raw) for i, raw in enumerate(data["observation"]))
        kinds: dict[str, str] = {}
        for e in entries:
            if kinds.setdefault(e.topic, e.kind) != e.kind:
                raise SpecError(f"topic {e.topic} is read as {kinds[e.topic]} and as {e.kind}; one type per topic")
        effector = data.get("effector_pose")
        if effector is not None and kinds.get(effector) != "PoseStamped":
            raise SpecError(f"effector_pose: {effector!r} is not a PoseStamped topic of the observation")
        scale = data.get("action_scale")
        action_scale = OGBENCH_ACTION_SCALE if scale is None else tuple(
            _numbers("action_scale", "action_scale", scale, len(scale) if isinstance(scale, list) else 1, 1.0))
        return ObservationSpec(name, entries, effector, action_scale, _joint_command(data.get("joint_command"), kinds))
    except SpecError as e:
        raise SpecError(f"observation_spec {name}: {e}") from None


def load_spec(value: str, env: str, obs_dim: int) -> ObservationSpec | None:
    """The node parameter's spec, validated against the checkpoint: None for `flat`, `standard_spec` for
    `standard`, else the YAML file at `value`."""
    import yaml

    if value in ("", FLAT):
        return None
    if value == STANDARD:
        spec = standard_spec(env)
    else:
        path = Path(value).expanduser()
        if not path.is_file():
            raise SpecError(f"observation_spec {value!r}: not flat, standard, or a readable YAML file")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            raise SpecError(f"observation_spec {value}: not valid YAML ({' '.join(str(e).split())})") from None
        spec = parse_spec(data, str(path))
    spec.check_size(obs_dim)
    return spec


# ---- the sim bridge's standard topics ----
def standard_spec_data(cubes: int) -> dict:
    """The spec (as YAML content) of OGBench's cube observation (CubeEnv.compute_observation) from the sim
    bridge's standard topics: joint_states, effector/pose, gripper/state and cube_<i>/pose, with OGBench's
    scalings ((p - (0.425, 0, 0)) * 10 for positions, 3 * the gripper opening)."""
    joints = [f"{j}_joint" for j in UR5E_JOINTS]
    xyz = ["position.x", "position.y", "position.z"]
    centre = {"offset": [0.425, 0.0, 0.0], "scale": 10.0}
    joint_state, pose = "sensor_msgs/msg/JointState", "geometry_msgs/msg/PoseStamped"
    entries = [{"topic": topics.JOINT_STATES, "type": joint_state, "field": "position", "joints": joints},
               {"topic": topics.JOINT_STATES, "type": joint_state, "field": "velocity", "joints": joints},
               {"topic": topics.EFFECTOR_POSE, "type": pose, "fields": xyz, **centre},
               {"topic": topics.EFFECTOR_POSE, "type": pose, "fields": ["yaw_cos", "yaw_sin"]},
               {"topic": topics.GRIPPER_STATE, "type": "sensor_msgs/msg/JointState", "field": "position",
                "joints": ["gripper"], "scale": 3.0},
               {"topic": topics.GRIPPER_STATE, "type": "sensor_msgs/msg/JointState", "field": "effort",
                "joints": ["gripper"]}]
    for i in range(cubes):
        pose = {"topic": topics.cube_pose(i), "type": "geometry_msgs/msg/PoseStamped"}
        entries += [{**pose, "fields": xyz, **centre},
                    {**pose, "fields": ["orientation.w", "orientation.x", "orientation.y", "orientation.z"]},
                    {**pose, "fields": ["yaw_cos", "yaw_sin"]}]
    return {"observation": entries, "effector_pose": topics.EFFECTOR_POSE, "action_scale": list(OGBENCH_ACTION_SCALE)}


def standard_spec(env: str) -> ObservationSpec:
    cubes = num_cubes(env)
    if cubes == 0:
        raise SpecError(f"observation_spec standard: covers OGBench's cube tasks, not {env}; give a spec file")
    return parse_spec(standard_spec_data(cubes), STANDARD)


# ---- reading messages ----
def yaw_of(qw: float, qx: float, qy: float, qz: float) -> np.float64:
    """Yaw about z of a unit quaternion, as OGBench computes it (lie.SO3.compute_yaw_radians): numpy float64
    arithmetic in the same order, so the standard spec rebuilds OGBench's vector bit for bit."""
    q0, q1, q2, q3 = np.float64(qw), np.float64(qx), np.float64(qy), np.float64(qz)
    return np.arctan2(2 * (q0 * q3 + q1 * q2), 1 - 2 * (q2**2 + q3**2))


def _pose_value(msg, name: str) -> float:
    if name in ("yaw_cos", "yaw_sin"):
        o = msg.pose.orientation
        yaw = np.array([yaw_of(o.w, o.x, o.y, o.z)])  # an array, as OGBench takes cos/sin of one
        return float((np.cos if name == "yaw_cos" else np.sin)(yaw)[0])
    part, axis = name.split(".")
    return getattr(getattr(msg.pose, part), axis)


def _twist_value(msg, name: str) -> float:
    part, axis = name.split(".")
    return getattr(getattr(msg.twist, part), axis)


def _joint_values(entry: Entry, msg) -> list[float]:
    values = getattr(msg, entry.joint_field)
    index = {n: i for i, n in enumerate(msg.name)}
    missing = [n for n in entry.names if n not in index]
    if missing:
        raise MessageRejected("missing_joint", f"{entry.topic} has no joint(s) {missing[:3]}")
    if len(values) != len(msg.name):
        raise MessageRejected("wrong_size", f"{entry.topic} has {len(values)} {entry.joint_field} values for "
                                            f"{len(msg.name)} joints")
    return [values[index[n]] for n in entry.names]


def _array_values(entry: Entry, msg) -> list[float]:
    data = msg.data
    if len(data) < entry.start + entry.size:
        raise MessageRejected("wrong_size", f"{entry.topic} has {len(data)} values, the spec reads "
                                            f"[{entry.start}:{entry.start + entry.size}]")
    return list(data[entry.start:entry.start + entry.size])


def raw_values(entry: Entry, msg) -> np.ndarray:
    """The entry's fields of `msg` as float64, before offset and scale."""
    if entry.kind == "JointState":
        values = _joint_values(entry, msg)
    elif entry.kind == "Float64MultiArray":
        values = _array_values(entry, msg)
    else:
        value = _pose_value if entry.kind == "PoseStamped" else _twist_value
        values = [value(msg, n) for n in entry.names]
    return np.asarray(values, dtype=np.float64)


def entry_values(entry: Entry, msg) -> np.ndarray:
    """(field - offset) * scale of every field; MessageRejected for non-finite values."""
    raw = raw_values(entry, msg)
    if not np.isfinite(raw).all():
        bad = [entry.names[i] for i in np.flatnonzero(~np.isfinite(raw))[:3]]
        raise MessageRejected("non_finite", f"{entry.topic} holds NaN/inf in {bad}")
    return (raw - entry.offset) * entry.scale


def message_stamp(kind: str, msg, received_ns: int) -> int:
    """The header stamp; a Float64MultiArray has none: its arrival time."""
    return received_ns if kind == "Float64MultiArray" else stamp_to_ns(msg.header.stamp)


# ---- assembling ----
class ObservationUnavailable(Exception):
    """No decision now: `reason` is the counter key (incomplete, stale, before_episode)."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason

    @property
    def counter(self) -> str:
        return f"{self.reason}_ticks"


@dataclass
class Reading:
    stamp_ns: int
    values: dict[int, np.ndarray]   # entry index -> its values


class ObservationAssembler:
    """The newest reading of every source topic, and the observation vector built from them."""

    def __init__(self, spec: ObservationSpec):
        self.spec = spec
        self.entries_of: dict[str, list[int]] = {}
        for i, e in enumerate(spec.entries):
            self.entries_of.setdefault(e.topic, []).append(i)
        self.readings: dict[str, Reading] = {}
        self.messages: dict[str, object] = {}   # the newest accepted message per topic (the adapters read it)

    def update(self, topic: str, msg, received_ns: int) -> None:
        """Take a message of a source topic; MessageRejected (and the previous reading kept) when it does not fit."""
        values = {i: entry_values(self.spec.entries[i], msg) for i in self.entries_of[topic]}
        self.readings[topic] = Reading(message_stamp(self.spec.sources[topic], msg, received_ns), values)
        self.messages[topic] = msg

    def clear(self) -> None:
        self.readings.clear()
        self.messages.clear()

    def assemble(self, now_ns: int, max_age_ns: int = 0, not_before_ns: int | None = None) -> tuple[int, np.ndarray]:
        """(stamp of the oldest source, the observation as float64); ObservationUnavailable when a source has not
        been heard from, is older than `max_age_ns` (0: no limit) by `now_ns`, or is stamped before
        `not_before_ns` (the episode's start: a decision never mixes in the previous episode's state)."""
        missing = [t for t in self.entries_of if t not in self.readings]
        if missing:
            raise ObservationUnavailable("incomplete", f"nothing received yet on {missing}")
        if max_age_ns > 0:
            old = {t: (now_ns - r.stamp_ns) / 1e9 for t, r in self.readings.items() if now_ns - r.stamp_ns > max_age_ns}
            if old:
                raise ObservationUnavailable("stale", ", ".join(f"{t} {a:.3f} s old" for t, a in old.items()))
        if not_before_ns is not None:
            early = [t for t, r in self.readings.items()
                     if self.spec.sources[t] != "Float64MultiArray" and r.stamp_ns < not_before_ns]
            if early:
                raise ObservationUnavailable("before_episode", f"{early} stamped before the episode's start")
        parts = [self.readings[e.topic].values[i] for i, e in enumerate(self.spec.entries)]
        return min(r.stamp_ns for r in self.readings.values()), np.concatenate(parts)
