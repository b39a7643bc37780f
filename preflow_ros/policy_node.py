"""`policy_node`: serves a PReFlow checkpoint on `observation` -> `action_chunk` (docs/design.md).

    policy_node                                     # embedded default policy, root namespace
    policy_node --ros-args -p checkpoint:=runs/preflow/checkpoint -p num_proposals:=8 -p record_dir:=bags/run1

Thin adapter: decisions come from `trainer.policy.Policy` through `preflow_ros.policy_runtime`;
episode bags through `preflow_ros.recording`; the Rerun view through `preflow_ros.rerun_viz.LiveView`
(`self.viz` is None when rerun_mode is off).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, Float32MultiArray, String
from trajectory_msgs.msg import JointTrajectory

from preflow_ros import conversions as cv
from preflow_ros import topics as tp
from preflow_ros.policy_runtime import NonFiniteDecision
from preflow_ros.ros_params import Param, declare
from trainer.config import PRECISIONS, SELECTIONS

PARAMS = (
    Param("checkpoint", "", "a shipped policy's name (preflow eval --list-policies) or a checkpoint directory; "
                            "'' = the embedded default policy"),
    Param("num_proposals", 0, "K behavior proposals per decision; 0 = the checkpoint's", min=0),
    Param("delta", -1.0, "refinement scale override; negative = the checkpoint's"),
    Param("selection", "", "proposal selection; '' = the checkpoint's", choices=("", *SELECTIONS)),
    Param("seed", 0, "noise seed used until an episode start event reseeds the policy"),
    Param("device", "cpu", "torch device (cpu, cuda, cuda:1, ...)"),
    Param("torch_threads", 1, "torch intra-op threads; 1 holds up on a shared machine (docs/reliability.md); "
                              "0 = torch's default (all cores)", min=0),
    Param("precision", "fp32", "compute precision of decisions (bf16 needs AMX/AVX512-BF16 or a GPU)",
          choices=PRECISIONS),
    Param("record_dir", "", "directory for one MCAP bag per episode; '' = no recording"),
    Param("record_flush_period", 1.0, "seconds between bag flushes: the most of an open episode a crash loses",
          min=0.01),
    Param("rerun_mode", "off", "Rerun view of proposals/refinements", choices=("off", "live", "file")),
    Param("rerun_path", "", "rerun_mode file: the .rrd path ('' = <record_dir or .>/preflow.rrd)"),
    Param("strict_labels", False, "reject observations whose labels differ from the policy's (else warn once)"),
    Param("stats_period", 10.0, "seconds between latency log lines and diagnostics messages", min=0.1),
    Param("execution", "naive", "chunk overlap under inference delay (docs/realtime.md): naive answers each "
                                "observation as it is; replace / rtc start the chunk with the actions that run "
                                "while it is computed and continue them (run the bridge with request_lead = d)",
          choices=("naive", "replace", "rtc")),
    Param("inference_delay", -1, "replace/rtc: control steps d from an observation to its chunk's first "
                                 "executable point; -1 = this node's p99 decision latency in steps", min=-1),
    Param("min_decision_ms", 0.0, "publish no sooner than this after an observation arrives: emulates a slower "
                                  "computer for tests and demos (blocks this node's executor meanwhile)", min=0.0),
)


class PolicyNode(Node):
    def __init__(self, qos: dict):
        super().__init__("policy_node")
        self.p = declare(self, PARAMS)
        self.runtime = self.load_runtime()
        self.recording = self.make_recording()
        self.viz = self.make_viz()
        self.chunk_pub = self.create_publisher(JointTrajectory, tp.ACTION_CHUNK, qos[tp.ACTION_CHUNK])
        self.trace_pubs = {t: self.create_publisher(Float32MultiArray, t, qos[t])
                           for t in (tp.PROPOSALS, tp.Q_VALUES, tp.REFINEMENT)}
        self.latency_pub = self.create_publisher(Float32, tp.LATENCY, qos[tp.LATENCY])
        self.diag_pub = self.create_publisher(DiagnosticArray, tp.DIAGNOSTICS, qos[tp.DIAGNOSTICS])
        # The executor serves ready subscriptions in creation order and the bridge delivers (acked)
        # a start event before the episode's first observation: the seed is applied before answering.
        # The bridge's step topics are for the bags; rewards also feed the Rerun view.
        for topic, kind, callback in ((tp.JOINT_STATES, JointState, None), (tp.REWARD, Float32, self.on_reward),
                                      (tp.EXECUTED_ACTION, JointState, None)):
            if self.recording is not None or (callback is not None and self.viz is not None):
                self.create_subscription(kind, topic, callback or (lambda m, t=topic: self.record(t, m)),
                                         qos[f"{topic}:record"])
        if self.recording is not None:
            self.create_timer(0.1, lambda: self.recording.poll(self.now_ns()))
        self.create_subscription(String, tp.EPISODE_EVENT, self.on_event, qos[tp.EPISODE_EVENT])
        self.create_subscription(JointState, tp.OBSERVATION, self.on_observation, qos[tp.OBSERVATION])
        self.create_timer(self.p.stats_period, self.report)
        pol = self.runtime.policy
        self.get_logger().info(f"serving {self.p.checkpoint or 'the embedded policy'} ({pol.env}): "
                               f"K={pol.num_proposals} "
                               f"selection={pol.selection} {pol.agent.summary()}")

    # ---- construction ----
    def load_runtime(self):
        import torch

        from preflow_ros.policy_runtime import PolicyRuntime
        from trainer.policy import Policy

        if self.p.torch_threads:
            torch.set_num_threads(self.p.torch_threads)
        policy = Policy.load(self.p.checkpoint or None, device=self.p.device,
                             num_proposals=self.p.num_proposals or None, selection=self.p.selection or None,
                             delta=self.p.delta if self.p.delta >= 0 else None, precision=self.p.precision)
        return PolicyRuntime(policy, self.p.seed, self.p.strict_labels, warn=self.get_logger().warn,
                             execution=self.p.execution, inference_delay=self.p.inference_delay)

    def make_recording(self):
        if not self.p.record_dir:
            return None
        try:
            from preflow_ros.bag_writer import EpisodeRecorder, make_run_meta
        except ImportError as e:
            self.get_logger().error(f"record_dir is set but the recorder is unavailable ({e}); not recording")
            return None
        from preflow_ros.recording import EpisodeRecording

        params = {spec.name: getattr(self.p, spec.name) for spec in PARAMS}
        recorder = EpisodeRecorder(Path(self.p.record_dir), make_run_meta(self.p.checkpoint or None, params),
                                   flush_interval_s=self.p.record_flush_period)
        return EpisodeRecording(recorder, self.runtime.policy.env)

    def make_viz(self):
        """The Rerun view (scene built now, before the first decision), or None when off or unavailable."""
        if self.p.rerun_mode == "off":
            return None
        try:
            from preflow_ros.rerun_viz import open_live_view
        except ImportError as e:
            self.get_logger().error(f"rerun_mode={self.p.rerun_mode} but rerun_viz is unavailable ({e})")
            return None
        path = self.p.rerun_path or str(Path(self.p.record_dir or ".") / "preflow.rrd")
        view = open_live_view(self.p.rerun_mode, path, task=self.runtime.policy.env)
        if view.scene_error:
            self.get_logger().warn(view.scene_error)
        return view

    # ---- callbacks ----
    def on_event(self, msg: String) -> None:
        self.guard("event_callback", lambda: self.serve_event(msg))

    def on_observation(self, msg: JointState) -> None:
        self.guard("observation_callback", lambda: self.serve_observation(msg))

    def on_reward(self, msg: Float32) -> None:
        self.record(tp.REWARD, msg)
        if self.viz is not None:
            self.guard("rerun", lambda: self.viz.on_reward(msg.data))

    def serve_event(self, msg: String) -> None:
        try:
            event = self.runtime.on_event(msg)
        except cv.MessageRejected as e:
            self.reject("episode event", e)
            return
        if self.recording is not None:
            self.guard("recording", lambda: self.recording.on_event(event, msg, self.now_ns()))
        if self.viz is not None:
            self.guard("rerun", lambda: self.viz.on_event(event))
        if event["event"] == "end":
            self.publish_diagnostics()

    def serve_observation(self, msg: JointState) -> None:
        received = time.perf_counter_ns()
        try:
            answer = self.runtime.answer(msg)
        except cv.MessageRejected as e:
            self.reject("observation", e)
            if isinstance(e, NonFiniteDecision):  # the bag keeps the state that produced it
                self.record(tp.OBSERVATION, msg)
            return
        wait_s = self.p.min_decision_ms / 1e3 - (time.perf_counter_ns() - received) / 1e9
        if wait_s > 0 and not answer.repeated:
            time.sleep(wait_s)
        self.chunk_pub.publish(answer.chunk)
        if answer.repeated:
            return
        latency_ns = time.perf_counter_ns() - received  # observation in -> chunk out, as the bridge sees it
        self.runtime.latency.add(latency_ns)
        trace = {**answer.trace, tp.LATENCY: Float32(data=latency_ns / 1e6)}
        for topic, m in trace.items():
            (self.latency_pub if topic == tp.LATENCY else self.trace_pubs[topic]).publish(m)
        for topic, m in ((tp.OBSERVATION, msg), (tp.ACTION_CHUNK, answer.chunk), *trace.items()):
            self.record(topic, m)
        if self.viz is not None:
            self.guard("rerun", lambda: self.viz.on_decision(answer.stamp_ns, answer.obs, answer.decision,
                                                            latency_ns / 1e6))

    # ---- helpers ----
    def now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def record(self, topic: str, msg) -> None:
        if self.recording is not None:
            self.guard("recording", lambda: self.recording.write(topic, msg, self.now_ns()))

    def guard(self, what: str, call) -> None:
        """Nothing may take the node down: validation rejects what it knows is bad (counted as
        rejected_*); anything else that raises in a callback, in recording or in the Rerun view is
        counted as <what>_errors, logged (throttled), and the node goes on serving."""
        try:
            call()
        except Exception as e:  # noqa: BLE001 - disk full, closed viewer, ...: all non-fatal here
            self.runtime.counts[f"{what}_errors"] += 1
            self.get_logger().error(f"{what} failed: {e}", throttle_duration_sec=5.0)

    def reject(self, what: str, e: cv.MessageRejected) -> None:
        self.runtime.counts[e.counter] += 1
        self.get_logger().warn(f"ignored {what}: {e}", throttle_duration_sec=1.0)

    def report(self) -> None:
        lat = self.runtime.latency.summary()
        if lat["count"]:
            self.get_logger().info(f"latency over {lat['count']} chunks: p50 {lat['p50_ms']} ms, "
                                   f"p99 {lat['p99_ms']} ms, max {lat['max_ms']} ms")
        self.publish_diagnostics()

    def publish_diagnostics(self) -> None:
        values = self.runtime.diagnostics()
        warn = any(k.startswith("rejected_") or k.endswith("_errors") or k == "non_finite_decisions" for k in values)
        self.diag_pub.publish(cv.diagnostics_msg("policy_node", self.runtime.policy.env, values, self.now_ns(), warn))

    def close(self) -> None:
        if self.recording is not None:
            self.guard("recording", self.recording.close)
        if self.viz is not None:
            self.guard("rerun", self.viz.close)


def main(args=None) -> int:
    from preflow_ros.ros_params import ParameterError
    from preflow_ros.spin import run_node
    from trainer.checkpoint import CheckpointError

    from trainer.precision import PrecisionError

    return run_node(lambda: PolicyNode(tp.qos_profiles()), "policy_node",
                    (ParameterError, CheckpointError, FileNotFoundError, PrecisionError), args)


if __name__ == "__main__":
    sys.exit(main())
