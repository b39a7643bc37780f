"""The ROS interface in one place: topic names, QoS and the q_values label of the interface table in
docs/design.md.

Names are relative, so a namespace or remapping moves the whole interface. QoS objects are
built by `qos_profiles()` and handed to the nodes by their `main` (nodes never hard-code QoS).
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
# std_msgs/String (JSON) per hold chunk sent without a decision: {"reason", "stamp_ns", "silence_ms"?}.
HOLD = "policy/hold"
# visualization_msgs/MarkerArray per decision: the K proposals' gripper paths, the pick, the chunk sent.
PROPOSAL_MARKERS = "policy/proposal_markers"
# Standard ROS health topic; both nodes publish their counters and latency here.
DIAGNOSTICS = "diagnostics"
RESET_SERVICE = "~/reset"      # sim_bridge: start a new episode; policy_node: forget the episode state
ENABLE_SERVICE = "~/enable"    # policy_node (std_srvs/SetBool): false = hold chunks, no decisions

# depth per topic; all RELIABLE. Observation depth 1: only the newest state matters.
# action_chunk 100: a flood of bad chunks must not push the one valid answer out of the queue.
DEPTH = {OBSERVATION: 1, ACTION_CHUNK: 100, JOINT_STATES: 10, EXECUTED_ACTION: 10, REWARD: 50, EPISODE_EVENT: 10,
         PROPOSALS: 10, Q_VALUES: 10, REFINEMENT: 10, LATENCY: 10, LIMITS: 10, HOLD: 10, PROPOSAL_MARKERS: 5,
         DIAGNOSTICS: 10}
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
