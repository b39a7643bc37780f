"""ROS message <-> numpy conversion and validation, shared by sim_bridge, policy_node and tools.

Pure functions on message objects: no node, no `rclpy.init`, so they are unit-tested directly.
Validation raises `MessageRejected(reason, detail)`; `reason` is a short counter key
(`empty`, `wrong_size`, `non_finite`, `too_long`, `stale`, ...) the nodes count and publish.
"""
from __future__ import annotations

import json
import math

import numpy as np

NS = 1_000_000_000


class MessageRejected(ValueError):
    """An input message the node will not act on; `reason` is the counter key."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail

    @property
    def counter(self) -> str:
        """The diagnostics counter this rejection increments."""
        return f"rejected_{self.reason}"


def message_class(name: str):
    """The message class of `package/msg/Type` (or `package/Type`)."""
    import importlib

    package, *_, type_name = name.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), type_name)


# ---- time ----
def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * NS + int(stamp.nanosec)


def ns_to_stamp(ns: int):
    from builtin_interfaces.msg import Time

    return Time(sec=int(ns // NS), nanosec=int(ns % NS))


def ns_to_duration(ns: int):
    from builtin_interfaces.msg import Duration

    return Duration(sec=int(ns // NS), nanosec=int(ns % NS))


# ---- observation: sensor_msgs/JointState, name[i] = label, position[i] = obs[i] ----
def observation_msg(obs: np.ndarray, labels: list[str], stamp_ns: int):
    from sensor_msgs.msg import JointState

    msg = JointState(name=list(labels), position=np.asarray(obs, dtype=np.float64).tolist())
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


def observation_from_msg(msg, obs_dim: int) -> tuple[int, np.ndarray]:
    """(stamp_ns, obs as float64). Rejects empty, wrong-sized and non-finite vectors."""
    n = len(msg.position)
    if n == 0:
        raise MessageRejected("empty", "observation has no positions")
    if n != obs_dim:
        raise MessageRejected("wrong_size", f"observation has {n} entries, the policy expects {obs_dim}")
    obs = np.asarray(msg.position, dtype=np.float64)
    if not np.isfinite(obs).all():
        bad = np.flatnonzero(~np.isfinite(obs))[:5].tolist()
        raise MessageRejected("non_finite", f"observation holds NaN/inf at indices {bad}")
    return stamp_to_ns(msg.header.stamp), obs


def joint_state_msg(names: list[str], positions, velocities, stamp_ns: int):
    from sensor_msgs.msg import JointState

    msg = JointState(name=list(names), position=np.asarray(positions, dtype=np.float64).tolist(),
                     velocity=np.asarray(velocities, dtype=np.float64).tolist())
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


# ---- the robot in standard messages (the sim bridge as a robot; docs/ros.md#on-your-robot) ----
GRIPPER_JOINT = "gripper"  # the one joint of gripper/state and command/gripper


def pose_msg(position, quat_wxyz, frame_id: str, stamp_ns: int):
    """geometry_msgs/PoseStamped from a position and a (w, x, y, z) quaternion."""
    from geometry_msgs.msg import PoseStamped

    msg = PoseStamped()
    msg.header.stamp, msg.header.frame_id = ns_to_stamp(stamp_ns), frame_id
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in position)
    q.w, q.x, q.y, q.z = (float(v) for v in quat_wxyz)
    return msg


def gripper_state_msg(opening: float, contact: float, stamp_ns: int):
    """sensor_msgs/JointState of the gripper: position = opening (0 closed .. 1 open), effort = contact (0 .. 1)."""
    from sensor_msgs.msg import JointState

    msg = JointState(name=[GRIPPER_JOINT], position=[float(opening)], effort=[float(contact)])
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


def clock_msg(stamp_ns: int):
    from rosgraph_msgs.msg import Clock

    return Clock(clock=ns_to_stamp(stamp_ns))


# ---- action chunk: trajectory_msgs/JointTrajectory, points[k].positions = action k ----
def chunk_msg(chunk: np.ndarray, stamp_ns: int, dt_ns: int, joint_names: list[str]):
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    msg = JointTrajectory(joint_names=list(joint_names))
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.points = [JointTrajectoryPoint(positions=np.asarray(a, dtype=np.float64).tolist(),
                                       time_from_start=ns_to_duration(k * dt_ns))
                  for k, a in enumerate(chunk)]
    return msg


def chunk_from_msg(msg, action_dim: int, max_points: int) -> tuple[int, np.ndarray]:
    """(stamp_ns, (n, action_dim) float64). Rejects empty, over-long, ragged and non-finite chunks."""
    n = len(msg.points)
    if n == 0:
        raise MessageRejected("empty", "action chunk has no points")
    if n > max_points:
        raise MessageRejected("too_long", f"action chunk has {n} points, at most {max_points} accepted")
    sizes = {len(p.positions) for p in msg.points}
    if sizes != {action_dim}:
        raise MessageRejected("wrong_size", f"chunk points have {sorted(sizes)} positions, the env takes {action_dim}")
    actions = np.array([p.positions for p in msg.points], dtype=np.float64)
    if not np.isfinite(actions).all():
        raise MessageRejected("non_finite", "action chunk holds NaN/inf")
    return stamp_to_ns(msg.header.stamp), actions


# ---- trace: std_msgs/Float32MultiArray with labelled layout.dim ----
def multiarray_msg(array: np.ndarray, labels: list[str]):
    """Row-major Float32MultiArray; dim[i] = (labels[i], shape[i], stride[i]) as in the msg docs."""
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension

    array = np.ascontiguousarray(array, dtype=np.float32)
    if len(labels) != array.ndim:
        raise ValueError(f"{len(labels)} labels for a {array.ndim}-d array")
    strides = [int(np.prod(array.shape[i:])) for i in range(array.ndim)]
    msg = Float32MultiArray(data=array.ravel().tolist())
    msg.layout.dim = [MultiArrayDimension(label=lab, size=int(s), stride=st)
                      for lab, s, st in zip(labels, array.shape, strides)]
    return msg


def array_from_multiarray(msg) -> tuple[np.ndarray, list[str]]:
    shape = [d.size for d in msg.layout.dim]
    data = np.asarray(msg.data, dtype=np.float32)[msg.layout.data_offset:]
    return data.reshape(shape), [d.label for d in msg.layout.dim]


# ---- episode/event: std_msgs/String holding JSON ----
def event_msg(event: dict):
    from std_msgs.msg import String

    return String(data=json.dumps(event, sort_keys=True))


# Every field an episode event may carry, with its rule. Integers are JSON integers (not booleans, not
# floats) in [0, 2**63): they reach torch.manual_seed, nanosecond arithmetic and message stamps.
MAX_INT = 2 ** 63 - 1
EVENT_INT_FIELDS = ("episode", "seed", "stamp_ns", "length", "episodes", "hold_ticks")
EVENT_STR_FIELDS = ("event", "task", "reason")
DT_NS_RANGE = (1_000_000, 10 * NS)  # a control period between 1 ms and 10 s
# The control period assumed until an episode's start event (or a bag's chunks) gives the env's own: OGBench
# manipulation runs at 20 Hz.
DEFAULT_DT_NS = 50_000_000
# The `finished` event repeats the run's end events (`ends`), because the event topic keeps only the latest event:
# a monitor that matched the bridge late still learns every outcome. Bounded so the message stays small (about
# 200 bytes an end); a longer run repeats its last MAX_ENDS ends.
MAX_ENDS = 10_000


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _number_in(value, low: float, high: float) -> bool:
    """A JSON number (int of any size or float, not bool) that is finite and within [low, high]."""
    if _is_int(value):
        return low <= value <= high
    return isinstance(value, float) and math.isfinite(value) and low <= value <= high


def validate_event(event) -> dict:
    """The event with every known field checked (type, finiteness, range); `dt_ns` made an int.
    Raises MessageRejected('bad_event') naming the first bad field. Unknown fields pass through."""
    if not isinstance(event, dict) or not isinstance(event.get("event"), str):
        raise MessageRejected("bad_event", "episode event must be a JSON object with an 'event' string")
    for name in EVENT_STR_FIELDS:
        if name in event and not (isinstance(event[name], str) and len(event[name]) <= 256):
            raise MessageRejected("bad_event", f"event field {name!r} must be a string of at most 256 characters")
    for name in EVENT_INT_FIELDS:
        if name in event and not (_is_int(event[name]) and 0 <= event[name] <= MAX_INT):
            raise MessageRejected("bad_event", f"event field {name!r}={event[name]!r:.40} must be an integer "
                                               f"in [0, 2**63)")
    if "dt_ns" in event:
        dt = event["dt_ns"]
        if not _number_in(dt, *DT_NS_RANGE):
            raise MessageRejected("bad_event", f"event field 'dt_ns'={dt!r:.40} must be a finite number of "
                                               f"nanoseconds in [{DT_NS_RANGE[0]}, {DT_NS_RANGE[1]}]")
        event = {**event, "dt_ns": int(dt)}
    if "success" in event and not isinstance(event["success"], bool):
        raise MessageRejected("bad_event", "event field 'success' must be true or false")
    if "return" in event and not _number_in(event["return"], -1e300, 1e300):
        raise MessageRejected("bad_event", "event field 'return' must be a finite number")
    if event["event"] == "start" and "seed" not in event:
        raise MessageRejected("bad_event", "start event without an integer seed")
    if "ends" in event:
        event = {**event, "ends": _validate_ends(event["ends"])}
    return event


def _validate_ends(ends) -> list[dict]:
    if not (isinstance(ends, list) and len(ends) <= MAX_ENDS):
        raise MessageRejected("bad_event", f"event field 'ends' must be a list of at most {MAX_ENDS} end events")
    for end in ends:
        if not (isinstance(end, dict) and end.get("event") == "end" and "ends" not in end):
            raise MessageRejected("bad_event", "event field 'ends' holds something other than an end event")
    return [validate_event(end) for end in ends]


def event_from_msg(msg) -> dict:
    try:
        event = json.loads(msg.data)
    except (json.JSONDecodeError, TypeError, RecursionError) as e:
        raise MessageRejected("bad_json", f"episode event is not JSON ({e})") from e
    return validate_event(event)


# ---- diagnostics: diagnostic_msgs/DiagnosticArray, the standard health topic ----
def diagnostics_array(statuses, hardware_id: str, stamp_ns: int):
    """One DiagnosticStatus per (name, level, message, values) row (`node_health.Status` or alike)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    msg = DiagnosticArray(status=[DiagnosticStatus(level=bytes([s.level]), name=s.name, hardware_id=hardware_id,
                                                   message=s.message,
                                                   values=[KeyValue(key=str(k), value=str(v))
                                                           for k, v in s.values.items()])
                                  for s in statuses])
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


def diagnostics_msg(name: str, hardware_id: str, values: dict, stamp_ns: int, warn: bool = False):
    """A single status: OK, or WARN with 'rejected input' (the sim bridge's health)."""
    from types import SimpleNamespace

    status = SimpleNamespace(name=name, level=1 if warn else 0, message="rejected input" if warn else "ok",
                             values=values)
    return diagnostics_array([status], hardware_id, stamp_ns)


def diagnostics_values(msg) -> dict[str, dict[str, str]]:
    """{status name: {key: value}} from a DiagnosticArray; the statuses of one node's concerns
    (`policy_node: input`, ...) are also merged under the node's name (`policy_node`)."""
    out = {s.name: {kv.key: kv.value for kv in s.values} for s in msg.status}
    for s in msg.status:
        node, sep, _ = s.name.partition(": ")
        if sep:
            out.setdefault(node, {}).update({kv.key: kv.value for kv in s.values})
    return out
