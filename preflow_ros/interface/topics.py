"""The ROS interface in one place: topic names, QoS and the q_values label of the interface table in
docs/design.md.

Names are relative, so a namespace or remapping moves the whole interface (`/clock` is the one absolute
name: ROS's own). QoS objects are built by `qos_profiles()` and handed to the nodes by their `main` (nodes
never hard-code QoS); every publisher and subscription is created through `entity_qos`, so its
reliability, durability, history and depth are also `qos_overrides./<topic>.<publisher|subscription>.*`
parameters (docs/ros.md#qos).
"""
from __future__ import annotations

OBSERVATION = "observation"
ACTION_CHUNK = "action_chunk"
JOINT_STATES = "joint_states"
# sensor_msgs/JointState per env step from the sim bridge (or a robot driver): the action actually applied
# (names = action labels), stamped with the state it was applied in. In real time this includes held
# zero actions and misses skipped points, so fine-tuning from bags learns what was executed.
EXECUTED_ACTION = "executed_action"
REWARD = "reward"
EPISODE_EVENT = "episode/event"
PROPOSALS = "policy/proposals"
Q_VALUES = "policy/q_values"
REFINEMENT = "policy/refinement"
# std_msgs/Float32, ms from observation received to chunk published (beyond DESIGN's table: the
# node's own timing, recorded so replay and Rerun can show latency over time).
LATENCY = "policy/latency"
# std_msgs/Float32MultiArray [h, A], only for a chunk the motion limits changed: sent minus refined.
LIMITS = "policy/limits"
# std_msgs/Float32MultiArray [d, A], per decision of a strategy that commits (replace, rtc): the committed prefix
# the decision was told, the d actions its node's last sent chunk runs while it is computed. Replay re-runs the
# decision with it and checks it against the schedule it rebuilds.
COMMITTED = "policy/committed"
# std_msgs/String (JSON) per hold chunk sent without a decision: {"reason", "stamp_ns", "silence_ms"?}.
HOLD = "policy/hold"
# visualization_msgs/MarkerArray per decision: the K proposals' gripper paths, the pick, the chunk sent.
PROPOSAL_MARKERS = "policy/proposal_markers"
# Standard ROS health topic; both nodes publish their counters and latency here.
DIAGNOSTICS = "diagnostics"
# The robot's side in standard messages (docs/ros.md#on-your-robot): what the sim bridge publishes as a robot
# would and an observation spec reads (preflow_ros/interface/observation_spec.py), and the commands a
# controller takes (preflow_ros/interface/commands.py).
CLOCK = "/clock"                            # rosgraph_msgs/Clock: the bridge's sim time (use_sim_time)
EFFECTOR_POSE = "effector/pose"             # geometry_msgs/PoseStamped: the gripper's pinch point
GRIPPER_STATE = "gripper/state"             # sensor_msgs/JointState, joint `gripper`: opening, contact
TWIST_COMMAND = "command/twist"             # geometry_msgs/TwistStamped per control tick
POSE_COMMAND = "command/pose"               # geometry_msgs/PoseStamped per control tick
GRIPPER_COMMAND = "command/gripper"         # sensor_msgs/JointState, joint `gripper`: opening rate
JOINT_TRAJECTORY_COMMAND = "command/joint_trajectory"  # trajectory_msgs/JointTrajectory per decision


def cube_pose(index: int) -> str:
    """geometry_msgs/PoseStamped of cube `index` (the sim's privileged object state)."""
    return f"cube_{index}/pose"


RESET_SERVICE = "~/reset"      # sim_bridge: start a new episode; policy_node: forget the episode state
ENABLE_SERVICE = "~/enable"    # policy_node (std_srvs/SetBool): false = hold chunks, no decisions

# depth per topic; all RELIABLE. Observation depth 1: only the newest state matters.
# action_chunk 100: a flood of bad chunks must not push the one valid answer out of the queue.
DEPTH = {OBSERVATION: 1, ACTION_CHUNK: 100, JOINT_STATES: 10, EXECUTED_ACTION: 10, REWARD: 50, EPISODE_EVENT: 10,
         PROPOSALS: 10, Q_VALUES: 10, REFINEMENT: 10, LATENCY: 10, LIMITS: 10, COMMITTED: 10, HOLD: 10,
         PROPOSAL_MARKERS: 5, DIAGNOSTICS: 10, CLOCK: 1, EFFECTOR_POSE: 10, GRIPPER_STATE: 10, TWIST_COMMAND: 10,
         POSE_COMMAND: 10, GRIPPER_COMMAND: 10, JOINT_TRAJECTORY_COMMAND: 10}
# The event publisher keeps only the latest event for late joiners: a node that starts mid-run
# must learn the current episode, not replay old starts (which would reseed it wrongly).
EVENT_PUBLISHER_DEPTH = 1
# A recorder must keep every step while the policy's decisions hold its executor (a few per chunk
# pile up); an episode's worth of queue means nothing is dropped between two drains.
RECORD_DEPTH = 1000


# The chosen proposal travels in the label of q_values' one dim, `proposal;selected=<k>` (docs/design.md's
# table): the three trace arrays alone do not say which proposal the chunk came from. The policy node
# writes it (policy_runtime.trace_messages), bags keep it verbatim, bags.reader reads it back.
SELECTED_KEY = "selected="


def selected_label(selected: int) -> str:
    return f"proposal;{SELECTED_KEY}{selected}"


def selected_from_label(label: str) -> int | None:
    """The index in a `selected_label`; None for a label without one."""
    _, sep, value = label.partition(SELECTED_KEY)
    return int(value) if sep and value.strip().isdigit() else None


# An observation spec's sources are sensor topics: BEST_EFFORT (which connects to best-effort and reliable
# publishers alike, as ROS's sensor-data profile does) and depth 1 (a decision reads only the newest sample).
# Lockstep runs make them RELIABLE by parameter (preflow demo does), so that no state is lost.
SENSOR_DEPTH = 1


def sensor_qos():
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=SENSOR_DEPTH, reliability=ReliabilityPolicy.BEST_EFFORT)


def entity_qos(profile, entity_id: str | None = None) -> dict:
    """Keyword arguments for create_publisher / create_subscription: a copy of `profile` (rclpy writes the
    overrides into the profile it is given) and the overriding options that make reliability, durability,
    history and depth parameters. `entity_id` tells two subscriptions of one node on one topic apart."""
    import copy

    from rclpy.qos_overriding_options import QoSOverridingOptions, QoSPolicyKind

    kinds = (QoSPolicyKind.RELIABILITY, QoSPolicyKind.DURABILITY, QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH)
    return {"qos_profile": copy.copy(profile),
            "qos_overriding_options": QoSOverridingOptions(kinds, entity_id=entity_id)}


def qos_overrides(topics, entity: str, **policies) -> dict:
    """The parameters that override `policies` (reliability='reliable', depth=10, ...) of a node's
    `entity` ('publisher' or 'subscription') on each of `topics`, nested as a params file holds them."""
    names = (t if t.startswith("/") else f"/{t}" for t in topics)
    return {"qos_overrides": {name: {entity: dict(policies)} for name in names}}


def qos_profiles() -> dict[str, object]:
    """QoSProfile per topic; `episode/event` is TRANSIENT_LOCAL (subscriber side, depth 10)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    profiles = {name: QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
                for name, depth in DEPTH.items()}
    profiles[EPISODE_EVENT] = QoSProfile(depth=DEPTH[EPISODE_EVENT], reliability=ReliabilityPolicy.RELIABLE,
                                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    profiles["episode/event:publisher"] = QoSProfile(depth=EVENT_PUBLISHER_DEPTH,
                                                     reliability=ReliabilityPolicy.RELIABLE,
                                                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    for name in (JOINT_STATES, REWARD, EXECUTED_ACTION):
        profiles[f"{name}:record"] = QoSProfile(depth=RECORD_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
    return profiles
