"""Command adapters: what a decision (an action chunk) becomes for the controller a robot runs.

The policy node's `command_interface` parameter picks one (contracts in docs/ros.md#command-interfaces):

- `chunk`: trajectory_msgs/JointTrajectory on `action_chunk` per decision, as always: `joint_names` = the
  action labels, point k = action k as the policy made it (normalised), `time_from_start` = k dt.
- `twist`: geometry_msgs/TwistStamped on `command/twist` at every control tick, for MoveIt Servo or a
  cartesian velocity controller: the tick's effector delta over dt (m/s along x, y, z and rad/s about z of
  `command_frame`), and the gripper's opening rate on `command/gripper` (sensor_msgs/JointState, joint
  `gripper`, velocity in openings per second).
- `pose`: geometry_msgs/PoseStamped targets on `command/pose` at every tick: the current effector pose (the
  spec's `effector_pose` topic) moved by the tick's delta, in that pose's frame; the gripper as for twist.
- `joint_trajectory`: trajectory_msgs/JointTrajectory on `command/joint_trajectory` per decision, for
  joint_trajectory_controller: the spec's `joint_command` joints by name, absolute positions (the current
  ones plus the scaled actions, accumulated, or offset + scale * action), point k at (k + 1) dt.

The cartesian interfaces read the action as OGBench's manipulation action (dx, dy, dz, dyaw, dgripper),
scaled by the spec's `action_scale` (metres, radians, openings per unit). Each interface's hold is its own
"stay": the zero chunk, a zero twist, the current pose, the current joint positions. Limits, the watchdog and
enable apply before this: an adapter only translates what the node decided to send.

`action_from_twist` is the way back, for the sim bridge: exact, because the node and the bridge scale by the
same factors (`velocity_factors`) and the env takes float32 actions (a float32 survives x * k / k in float64).
"""
from __future__ import annotations

import numpy as np

from preflow_ros.interface import conversions
from preflow_ros.interface.topics import (
    ACTION_CHUNK,
    GRIPPER_COMMAND,
    JOINT_TRAJECTORY_COMMAND,
    POSE_COMMAND,
    TWIST_COMMAND,
)
from trainer.errors import UserError

INTERFACES = ("chunk", "twist", "pose", "joint_trajectory")
CARTESIAN_ACTION_DIM = 5   # dx, dy, dz, dyaw, dgripper


class CommandError(UserError, ValueError):
    """A command interface that cannot serve this policy or spec: a configure failure with this reason."""


def velocity_factors(action_scale, dt_ns: int) -> np.ndarray:
    """Per action dimension: the physical rate of one unit of action held for one control period."""
    return np.asarray(action_scale, dtype=np.float64) / (dt_ns / conversions.NS)


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions: the rotation b, then a."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def about_z(angle: float) -> np.ndarray:
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


# ---- the messages ----
def twist_msg(rates: np.ndarray, frame_id: str, stamp_ns: int):
    """TwistStamped of the first four rates (vx, vy, vz, wz)."""
    from geometry_msgs.msg import TwistStamped

    msg = TwistStamped()
    msg.header.stamp, msg.header.frame_id = conversions.ns_to_stamp(stamp_ns), frame_id
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = (float(v) for v in rates[:3])
    msg.twist.angular.z = float(rates[3])
    return msg


def gripper_command_msg(rate: float, stamp_ns: int):
    from sensor_msgs.msg import JointState

    msg = JointState(name=[conversions.GRIPPER_JOINT], velocity=[float(rate)])
    msg.header.stamp = conversions.ns_to_stamp(stamp_ns)
    return msg


def moved_pose(current, delta: np.ndarray, stamp_ns: int):
    """`current` (PoseStamped) translated by delta[:3] and turned by delta[3] about its frame's z axis."""
    p, o = current.pose.position, current.pose.orientation
    position = np.array([p.x, p.y, p.z]) + delta[:3]
    quat = quat_multiply(about_z(delta[3]), [o.w, o.x, o.y, o.z])
    return conversions.pose_msg(position, quat / np.linalg.norm(quat), current.header.frame_id, stamp_ns)


def joint_targets_msg(joints, positions: np.ndarray, stamp_ns: int, dt_ns: int):
    """JointTrajectory with `positions[k]` at (k + 1) dt: where each action has moved the joints by its tick's end."""
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    msg = JointTrajectory(joint_names=list(joints))
    msg.header.stamp = conversions.ns_to_stamp(stamp_ns)
    msg.points = [JointTrajectoryPoint(positions=[float(v) for v in q],
                                       time_from_start=conversions.ns_to_duration((k + 1) * dt_ns))
                  for k, q in enumerate(positions)]
    return msg


# ---- the way back (the sim bridge takes the twist interface) ----
def twist_from_msg(msg, frame_id: str) -> tuple[int, np.ndarray]:
    """(stamp, (vx, vy, vz, wz)); rejects another frame, rotation about x or y, and NaN/inf."""
    if msg.header.frame_id != frame_id:
        raise conversions.MessageRejected("wrong_frame", f"twist in frame {msg.header.frame_id!r}, the robot takes "
                                                         f"{frame_id!r}")
    t = msg.twist
    rates = np.array([t.linear.x, t.linear.y, t.linear.z, t.angular.z], dtype=np.float64)
    if not np.isfinite(rates).all() or not (np.isfinite(t.angular.x) and np.isfinite(t.angular.y)):
        raise conversions.MessageRejected("non_finite", "twist holds NaN/inf")
    if t.angular.x or t.angular.y:
        raise conversions.MessageRejected("unsupported", "the effector turns about z only; angular x and y must be 0")
    return conversions.stamp_to_ns(msg.header.stamp), rates


def gripper_rate_from_msg(msg) -> tuple[int, float]:
    if list(msg.name) != [conversions.GRIPPER_JOINT] or len(msg.velocity) != 1 or not np.isfinite(msg.velocity[0]):
        raise conversions.MessageRejected("bad_gripper", f"a gripper command is joint {conversions.GRIPPER_JOINT!r} "
                                                         "with one finite velocity")
    return conversions.stamp_to_ns(msg.header.stamp), float(msg.velocity[0])


def action_from_twist(rates: np.ndarray, gripper_rate: float, action_scale, dt_ns: int) -> np.ndarray:
    """The normalised action (dx, dy, dz, dyaw, dgripper) a twist and a gripper rate carry: twist_msg's inverse."""
    return np.append(rates, gripper_rate) / velocity_factors(action_scale, dt_ns)


# ---- the adapters: decision / tick / hold -> [(topic, message)] ----
class ChunkCommands:
    """Today's interface: the chunk itself, per decision; the hold chunk (zeros) as the stay."""

    topics = {ACTION_CHUNK: "trajectory_msgs/msg/JointTrajectory"}

    def decision(self, answer, dt_ns: int) -> list:
        return [(ACTION_CHUNK, answer.chunk)]

    def tick(self, stamp_ns: int, action, dt_ns: int) -> list:
        return []

    def hold(self, stamp_ns: int, hold_chunk, dt_ns: int) -> list:
        return [(ACTION_CHUNK, hold_chunk)]


class TwistCommands:
    """Each tick's action as velocities; no action (nothing scheduled, or a hold) is the zero twist."""

    topics = {GRIPPER_COMMAND: "sensor_msgs/msg/JointState", TWIST_COMMAND: "geometry_msgs/msg/TwistStamped"}

    def __init__(self, action_scale, frame_id: str):
        self.action_scale, self.frame_id = action_scale, frame_id

    def decision(self, answer, dt_ns: int) -> list:
        return []   # the decision's first point goes out with this tick's command

    def tick(self, stamp_ns: int, action, dt_ns: int) -> list:
        rates = np.zeros(CARTESIAN_ACTION_DIM) if action is None else \
            np.asarray(action, dtype=np.float64) * velocity_factors(self.action_scale, dt_ns)
        # the gripper first: the bridge pairs it with the twist of the same stamp
        return [(GRIPPER_COMMAND, gripper_command_msg(rates[4], stamp_ns)),
                (TWIST_COMMAND, twist_msg(rates, self.frame_id, stamp_ns))]

    def hold(self, stamp_ns: int, hold_chunk, dt_ns: int) -> list:
        return self.tick(stamp_ns, None, dt_ns)


class PoseCommands(TwistCommands):
    """Each tick: the current effector pose moved by the tick's delta; no action is the current pose."""

    topics = {GRIPPER_COMMAND: "sensor_msgs/msg/JointState", POSE_COMMAND: "geometry_msgs/msg/PoseStamped"}

    def __init__(self, action_scale, messages: dict, effector_topic: str):
        super().__init__(action_scale, "")
        self.messages, self.effector_topic = messages, effector_topic

    def tick(self, stamp_ns: int, action, dt_ns: int) -> list:
        current = self.messages.get(self.effector_topic)
        if current is None:
            return []   # no pose heard yet: nothing to hold or move (no decision has been made either)
        action = np.zeros(CARTESIAN_ACTION_DIM) if action is None else np.asarray(action, dtype=np.float64)
        delta = action * np.asarray(self.action_scale, dtype=np.float64)
        rate = delta[4] / (dt_ns / conversions.NS)
        return [(GRIPPER_COMMAND, gripper_command_msg(rate, stamp_ns)),
                (POSE_COMMAND, moved_pose(current, delta, stamp_ns))]


class JointTrajectoryCommands:
    """Per decision: the chunk as absolute joint targets; the hold is one point at the current positions."""

    topics = {JOINT_TRAJECTORY_COMMAND: "trajectory_msgs/msg/JointTrajectory"}

    def __init__(self, joint_command, messages: dict):
        self.jc, self.messages = joint_command, messages

    def current(self) -> np.ndarray | None:
        msg = self.messages.get(self.jc.topic)
        if msg is None:
            return None
        index = {n: i for i, n in enumerate(msg.name)}
        if any(j not in index for j in self.jc.joints) or len(msg.position) != len(msg.name):
            raise conversions.MessageRejected("missing_joint",
                                              f"{self.jc.topic} lacks a position of {list(self.jc.joints)}")
        return np.array([msg.position[index[j]] for j in self.jc.joints], dtype=np.float64)

    def targets(self, chunk: np.ndarray, current: np.ndarray) -> np.ndarray:
        scaled = np.asarray(chunk, dtype=np.float64) * self.jc.scale
        return current + np.cumsum(scaled, axis=0) if self.jc.relative else self.jc.offset + scaled

    def decision(self, answer, dt_ns: int) -> list:
        current = self.current()
        if current is None:
            return []
        positions = self.targets(answer.sent, current)
        return [(JOINT_TRAJECTORY_COMMAND, joint_targets_msg(self.jc.joints, positions, answer.stamp_ns, dt_ns))]

    def tick(self, stamp_ns: int, action, dt_ns: int) -> list:
        return []

    def hold(self, stamp_ns: int, hold_chunk, dt_ns: int) -> list:
        current = self.current()
        if current is None:
            return []
        return [(JOINT_TRAJECTORY_COMMAND, joint_targets_msg(self.jc.joints, current[None], stamp_ns, dt_ns))]


def make_commands(interface: str, spec, action_dim: int, frame_id: str, messages: dict):
    """The adapter for `interface`, checked against the spec and the policy; CommandError says what is missing.
    `messages`: the newest message per observed topic (ObservationAssembler.messages), read at each command."""
    if interface == "chunk":
        return ChunkCommands()
    if spec is None:
        raise CommandError(f"command_interface {interface} needs an observation_spec (not flat): it commands on the "
                           "node's control clock")
    if interface in ("twist", "pose"):
        if action_dim != CARTESIAN_ACTION_DIM or len(spec.action_scale) != CARTESIAN_ACTION_DIM:
            raise CommandError(f"command_interface {interface} takes (dx, dy, dz, dyaw, dgripper) actions; the policy "
                               f"has {action_dim} dimensions and the spec's action_scale {len(spec.action_scale)}")
        if interface == "twist":
            return TwistCommands(spec.action_scale, frame_id)
        if spec.effector_pose is None:
            raise CommandError("command_interface pose needs the spec's effector_pose: the topic of the current pose")
        return PoseCommands(spec.action_scale, messages, spec.effector_pose)
    if interface == "joint_trajectory":
        jc = spec.joint_command
        if jc is None or len(jc.joints) != action_dim:
            raise CommandError(f"command_interface joint_trajectory needs the spec's joint_command with one joint per "
                               f"action dimension ({action_dim})")
        return JointTrajectoryCommands(jc, messages)
    raise CommandError(f"command_interface {interface!r} is not one of {', '.join(INTERFACES)}")
