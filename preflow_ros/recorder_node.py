"""`recorder_node`: record episode bags from the topics alone (the policy node need not record).

    python -m preflow_ros.recorder_node --ros-args -p out_dir:=bags/run1 -p checkpoint:=embedded

Subscribes to every topic of the interface (`preflow_ros.interface.topics`), splits episodes on
`episode/event` start/end exactly like the policy node's own recording (`preflow_ros.bags.recording`),
and writes one MCAP per episode through `EpisodeRecorder`. The checkpoint cannot be seen on the
wire, so its identity comes from the `checkpoint` parameter; without it, replay needs --checkpoint.
"""
from __future__ import annotations

import sys
from pathlib import Path

from rclpy.node import Node

from preflow_ros.interface import conversions, topics
from preflow_ros.interface.params import Param, declare

PARAMS = (
    Param("out_dir", "bags", "directory for one MCAP bag per episode"),
    Param("checkpoint", "", "checkpoint the policy serves, stored as the bags' identity "
                            "('' = unknown, 'embedded' = the embedded default policy)"),
    Param("task", "", "env name for bags of runs without episode events"),
    Param("grace", 0.3, "seconds after an episode's end event before its bag is closed", min=0.0),
)


def message_types() -> dict:
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float32, Float32MultiArray, String
    from trajectory_msgs.msg import JointTrajectory

    return {topics.EPISODE_EVENT: String, topics.OBSERVATION: JointState, topics.ACTION_CHUNK: JointTrajectory,
            topics.JOINT_STATES: JointState, topics.EXECUTED_ACTION: JointState, topics.REWARD: Float32,
            topics.PROPOSALS: Float32MultiArray,
            topics.Q_VALUES: Float32MultiArray, topics.REFINEMENT: Float32MultiArray, topics.LATENCY: Float32,
            topics.DIAGNOSTICS: DiagnosticArray}


def recorder_qos() -> dict:
    """Deep RELIABLE queues on every topic (a recorder must not drop what it falls behind on, even
    `observation`, depth 1 for the policy); events keep the interface's TRANSIENT_LOCAL profile."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    depth = getattr(topics, "RECORD_DEPTH", 1000)
    qos = {t: QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE) for t in message_types()}
    qos[topics.EPISODE_EVENT] = topics.qos_profiles()[topics.EPISODE_EVENT]
    return qos


def run_meta(checkpoint: str, params: dict) -> dict:
    from preflow_ros.bags.writer import make_run_meta

    if not checkpoint:
        return {"checkpoint": {}, "params": params, "source": "recorder_node"}
    meta = make_run_meta(None if checkpoint == "embedded" else checkpoint, params)
    return {**meta, "source": "recorder_node"}


class RecorderNode(Node):
    def __init__(self, qos: dict):
        super().__init__("recorder_node")
        from preflow_ros.bags.recording import EpisodeRecording
        from preflow_ros.bags.writer import EpisodeRecorder

        self.params = declare(self, PARAMS)
        recorder = EpisodeRecorder(Path(self.params.out_dir), run_meta(self.params.checkpoint, vars(self.params)))
        self.recording = EpisodeRecording(recorder, self.params.task, grace_ns=int(self.params.grace * 1e9))
        # Events first: the executor serves subscriptions in creation order, so a start opens its bag
        # before the first observation of that episode is filed.
        for topic, kind in message_types().items():
            self.create_subscription(kind, topic, lambda m, t=topic: self.on_message(t, m),
                                     **topics.entity_qos(qos[topic]))
        self.create_timer(0.1, lambda: self.recording.poll(self.now_ns()))
        self.get_logger().info(f"recording episodes to {self.params.out_dir}")

    def now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def on_message(self, topic: str, msg) -> None:
        try:
            if topic == topics.EPISODE_EVENT:
                self.recording.on_event(conversions.event_from_msg(msg), msg, self.now_ns())
            else:
                self.recording.write(topic, msg, self.now_ns())
        except conversions.MessageRejected as e:
            self.get_logger().warn(f"ignored episode event: {e}", throttle_duration_sec=1.0)
        except Exception as e:  # noqa: BLE001 - disk full etc.: log and keep recording what we can
            self.get_logger().error(f"recording {topic} failed: {e}", throttle_duration_sec=5.0)

    def close(self) -> Path | None:
        """Finish the ended episode; one still running is kept as `.incomplete.mcap`."""
        return self.recording.close()


def main(args=None) -> int:
    from preflow_ros.interface.params import ParameterError
    from preflow_ros.interface.spin import run_node
    from trainer.checkpoint import CheckpointError

    # run_node: a signal only sets a flag, so an episode being finalised is never interrupted mid-write
    return run_node(lambda: RecorderNode(recorder_qos()), "recorder_node",
                    (ParameterError, CheckpointError, FileNotFoundError), args)


if __name__ == "__main__":
    sys.exit(main())
