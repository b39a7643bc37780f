"""ROS message <-> numpy conversion and validation, shared by sim_bridge, policy_node and tools.

Pure functions on message objects: no node, no `rclpy.init`, so they are unit-tested directly.
Validation raises `MessageRejected(reason, detail)`; `reason` is a short counter key
(`empty`, `wrong_size`, `non_finite`, `too_long`, `stale`, ...) the nodes count and publish.
"""
from __future__ import annotations

import json

import numpy as np

NS = 1_000_000_000


class MessageRejected(ValueError):
    """An input message the node will not act on; `reason` is the counter key."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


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


def event_from_msg(msg) -> dict:
    try:
        event = json.loads(msg.data)
    except (json.JSONDecodeError, TypeError) as e:
        raise MessageRejected("bad_json", f"episode event is not JSON ({e})") from e
    if not isinstance(event, dict) or not isinstance(event.get("event"), str):
        raise MessageRejected("bad_event", "episode event must be a JSON object with an 'event' string")
    return event


# ---- diagnostics: diagnostic_msgs/DiagnosticArray, the standard health topic ----
def diagnostics_msg(name: str, hardware_id: str, values: dict, stamp_ns: int, warn: bool = False):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus(level=DiagnosticStatus.WARN if warn else DiagnosticStatus.OK, name=name,
                              hardware_id=hardware_id, message="rejected input" if warn else "ok",
                              values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()])
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


def diagnostics_values(msg) -> dict[str, dict[str, str]]:
    """{status name: {key: value}} from a DiagnosticArray."""
    return {s.name: {kv.key: kv.value for kv in s.values} for s in msg.status}
