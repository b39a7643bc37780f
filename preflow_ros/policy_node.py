"""`policy_node`: serves a PReFlow checkpoint on `observation` -> `action_chunk` as a managed (lifecycle) node.

    policy_node                                     # embedded default policy, autostart: configured and active
    policy_node --ros-args -p checkpoint:=runs/preflow/checkpoint -p num_proposals:=8 -p record_dir:=bags/run1
    policy_node --ros-args -p autostart:=false      # wait for a supervisor's configure / activate
    policy_node --ros-args -p observation_spec:=my_robot.yaml -p command_interface:=twist -p use_sim_time:=true

Observations: `flat` (the default) answers each message on `observation` as it comes; with an observation spec
(`preflow_ros.interface.observation_spec`) the node reads standard topics and decides on its own control clock
when the running chunk needs a successor (`preflow_ros.control_loop`). Commands: `command_interface` picks the
adapter (`preflow_ros.interface.commands`): the chunk itself, a twist or a pose per tick, or a joint trajectory.

States (docs/ros.md; the transitions, parameter handling and hold rule are `preflow_ros.managed_node`'s):
*configure* loads and warms up the policy, checks the motion limits and opens recording; *activate* starts
answering observations; *deactivate* sends one hold chunk and stops; *cleanup* releases the policy and closes
the open bag; *shutdown* from any state. A failed configure leaves the node unconfigured with the reason logged
and in diagnostics. Parameters (`preflow_ros.policy_params.PARAMS`) can be changed while unconfigured and take
effect at the next configure.

Thin adapter: decisions come from `trainer.policy.Policy` through `preflow_ros.policy_runtime`; limits and
the watchdog from `preflow_ros.safety`; the control clock from `preflow_ros.control_loop`; health from
`preflow_ros.node_health`; episode bags through
`preflow_ros.bags.recording`; the Rerun view through `preflow_ros.viz.rerun_viz.LiveView`; markers through
`preflow_ros.viz.markers`.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, Float32MultiArray, String
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import MarkerArray

from preflow_ros.interface import conversions, topics
from preflow_ros.interface.guard import CallbackGuard
from preflow_ros.managed_node import ManagedNode
from preflow_ros.node_health import HealthReport, NodeState
from preflow_ros.policy_params import PARAMS
from preflow_ros.policy_runtime import NonFiniteDecision
from preflow_ros.safety import Watchdog, watchdog_timeout_ns
from preflow_ros.viz.decision_paths import ACTION_POSITION_SCALE_M, decision_paths, effector_from_observation
from preflow_ros.viz.markers import proposal_markers


class PolicyNode(ManagedNode):
    def __init__(self, qos: dict):
        super().__init__("policy_node", PARAMS)
        self.qos, self.enabled = qos, True
        self.runtime = self.recording = self.viz = None
        self.spec = self.loop = self.commands = None  # with an observation spec: its control loop; the adapter
        self.watchdog, self.watchdog_tripped, self.last_obs_stamp = Watchdog(0), False, None
        # Inside an episode? None: no episode events seen (a robot without them: every answer arms the
        # watchdog); True between a start and its end event; False after an end (silence is expected).
        self.in_episode: bool | None = None
        self.entities: list = []  # what configure creates and cleanup destroys
        self.health = HealthReport("policy_node")
        self.guard = CallbackGuard(self.get_logger(), lambda: self.runtime.counts if self.runtime else None)
        self.reject = self.guard.reject
        # Housekeeping runs on the steady clock: under use_sim_time a paused simulation must not pause the
        # watchdog, and diagnostics go on while the sim clock stands still.
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)
        # Health, enable and reset exist in every state: a supervisor sees why a node is not active.
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS,
                                              **topics.entity_qos(qos[topics.DIAGNOSTICS]))
        self.create_service(SetBool, topics.ENABLE_SERVICE, self.on_enable)
        self.create_service(Trigger, topics.RESET_SERVICE, self.on_reset)
        self.steady_timer(self.params.diagnostics_period,
                          lambda: self.guard("diagnostics", self.publish_diagnostics))
        if self.params.autostart:
            self.autostart()

    # ---- lifecycle (preflow_ros/managed_node.py runs the transitions) ----
    def configure_node(self) -> None:
        self.runtime = self.load_runtime()
        self.make_control()
        self.recording = self.make_recording()
        self.viz = self.make_viz()
        self.create_interface()
        policy = self.runtime.policy
        self.get_logger().info(f"configured {self.params.checkpoint or 'the embedded policy'} ({policy.env}): "
                               f"K={policy.num_proposals} selection={policy.selection} {policy.agent.summary()}; "
                               f"observation {self.params.observation_spec}, commands {self.params.command_interface}")

    def activate_node(self) -> None:
        self.watchdog_tripped = False
        self.watchdog.disarm()  # armed by the first fresh observation
        if self.loop is not None:
            self.loop.restart()

    def deactivate_node(self) -> None:
        self.watchdog.disarm()

    # ---- construction (configure) and release (cleanup) ----
    def load_runtime(self):
        import torch

        from preflow_ros.policy_runtime import PolicyRuntime, load_policy

        if self.params.torch_threads:
            torch.set_num_threads(self.params.torch_threads)
        return PolicyRuntime.from_params(load_policy(self.params), self.params, warn=self.get_logger().warn)

    def make_control(self) -> None:
        """The observation spec (validated against the checkpoint), its control loop, and the command adapter."""
        from preflow_ros.control_loop import ControlLoop
        from preflow_ros.interface.commands import make_commands
        from preflow_ros.interface.observation_spec import ObservationAssembler, load_spec

        policy = self.runtime.policy
        self.spec = load_spec(self.params.observation_spec, policy.env, policy.obs_dim)
        assembler = ObservationAssembler(self.spec) if self.spec is not None else None
        self.commands = make_commands(self.params.command_interface, self.spec, policy.action_dim,
                                      self.params.command_frame, assembler.messages if assembler is not None else {})
        self.loop = ControlLoop(self.runtime, assembler) if assembler is not None else None

    def make_recording(self):
        if not self.params.record_dir:
            return None
        try:
            from preflow_ros.bags.writer import EpisodeRecorder, make_run_meta
        except ImportError as e:
            self.get_logger().error(f"record_dir is set but the recorder is unavailable ({e}); not recording")
            return None
        from preflow_ros.bags.recording import EpisodeRecording

        params = {spec.name: getattr(self.params, spec.name) for spec in PARAMS}
        run_meta = make_run_meta(self.params.checkpoint or None, params, self.runtime.strategy.describe())
        recorder = EpisodeRecorder(Path(self.params.record_dir), run_meta,
                                   flush_interval_s=self.params.record_flush_period)
        return EpisodeRecording(recorder, self.runtime.policy.env)

    def make_viz(self):
        """The Rerun view (scene built now, before the first decision), or None when off or unavailable."""
        if self.params.rerun_mode == "off":
            return None
        try:
            from preflow_ros.viz.rerun_viz import open_live_view
        except ImportError as e:
            self.get_logger().error(f"rerun_mode={self.params.rerun_mode} but rerun_viz is unavailable ({e})")
            return None
        path = self.params.rerun_path or str(Path(self.params.record_dir or ".") / "preflow.rrd")
        view = open_live_view(self.params.rerun_mode, path, task=self.runtime.policy.env)
        if view.scene_error:
            self.get_logger().warn(view.scene_error)
        return view

    def create_interface(self) -> None:
        qos, add = self.qos, self.entities.append

        def publisher(kind, topic):  # lifecycle: publishes only while active (a hold on deactivate goes out first)
            pub = self.create_lifecycle_publisher(kind, topic, **topics.entity_qos(qos[topic]))
            add(("publisher", pub))
            return pub

        def subscription(kind, topic, callback, profile, entity_id=None):
            qos_kwargs = topics.entity_qos(profile, entity_id)
            add(("subscription", self.create_subscription(kind, topic, callback, **qos_kwargs)))

        self.command_pubs = {topic: publisher(conversions.message_class(kind), topic)
                             for topic, kind in self.commands.topics.items()}
        self.trace_pubs = {t: publisher(Float32MultiArray, t) for t in (topics.PROPOSALS, topics.Q_VALUES,
                                                                        topics.REFINEMENT, topics.LIMITS,
                                                                        topics.COMMITTED)}
        self.latency_pub = publisher(Float32, topics.LATENCY)
        self.hold_pub = publisher(String, topics.HOLD)
        self.marker_pub = publisher(MarkerArray, topics.PROPOSAL_MARKERS)
        # The executor serves ready subscriptions in creation order and the bridge delivers (acked)
        # a start event before the episode's first observation: the seed is applied before answering.
        # The bridge's step topics are for the bags; rewards also feed the Rerun view.
        for topic, kind, callback in ((topics.JOINT_STATES, JointState, None), (topics.REWARD, Float32, self.on_reward),
                                      (topics.EXECUTED_ACTION, JointState, None)):
            if self.recording is not None or (callback is not None and self.viz is not None):
                subscription(kind, topic, callback or (lambda m, t=topic: self.record(t, m)), qos[f"{topic}:record"],
                             "record")
        if self.recording is not None:
            add(("timer", self.steady_timer(0.1, lambda: self.guard("recording",
                                                                     lambda: self.recording.poll(self.system_ns())))))
        subscription(String, topics.EPISODE_EVENT, self.on_event, qos[topics.EPISODE_EVENT])
        if self.loop is None:
            subscription(JointState, topics.OBSERVATION, self.on_observation, qos[topics.OBSERVATION])
        else:
            from preflow_ros.interface.observation_spec import MESSAGE_TYPES

            for topic, kind in self.spec.sources.items():
                subscription(conversions.message_class(MESSAGE_TYPES[kind]), topic,
                             lambda m, t=topic: self.on_source(t, m), topics.sensor_qos())
            poll = self.steady_timer(self.control_poll_period(), lambda: self.guard("control", self.serve_tick))
            add(("timer", poll))
        add(("timer", self.steady_timer(self.params.stats_period, self.log_latency)))
        add(("timer", self.steady_timer(self.watchdog_period(), lambda: self.guard("watchdog", self.check_watchdog))))

    def release_node(self) -> None:
        """Close the bag and the Rerun view, destroy what configure created, drop the policy."""
        self.close_outputs()
        for kind, entity in reversed(self.entities):
            if kind == "publisher":
                self.destroy_lifecycle_publisher(entity)
            elif kind == "subscription":
                self.destroy_subscription(entity)
            else:
                self.destroy_timer(entity)
        self.entities.clear()
        self.runtime = self.recording = self.viz = None
        self.spec = self.loop = self.commands = None
        self.watchdog_tripped, self.last_obs_stamp, self.in_episode = False, None, None
        self.watchdog.disarm()

    def close_outputs(self) -> None:
        if self.recording is not None:
            self.guard("recording", self.recording.close)
        if self.viz is not None:
            self.guard("rerun", self.viz.close)
        self.recording = self.viz = None

    # ---- callbacks ----
    def on_event(self, msg: String) -> None:
        self.guard("event_callback", lambda: self.serve_event(msg))

    def on_observation(self, msg: JointState) -> None:
        self.guard("observation_callback", lambda: self.serve_observation(msg))

    def on_source(self, topic: str, msg) -> None:
        """A message of an observation spec's source: kept as that topic's newest reading (decisions come at ticks)."""
        self.guard("observation_callback", lambda: self.loop.assembler.update(topic, msg, self.now_ns()))

    def on_reward(self, msg: Float32) -> None:
        self.record(topics.REWARD, msg)
        if self.viz is not None:
            self.guard("rerun", lambda: self.viz.on_reward(msg.data))

    def on_enable(self, request, response):
        response.success, response.message = True, self.guard("enable", lambda: self.serve_enable(request.data)) or ""
        return response

    def on_reset(self, request, response):
        message = self.guard("reset", self.serve_reset)
        response.success, response.message = message is not None and self.runtime is not None, message or ""
        return response

    def serve_event(self, msg: String) -> None:
        try:
            event = self.runtime.on_event(msg)
        except conversions.MessageRejected as e:
            self.reject("episode event", e)
            return
        if event["event"] in ("end", "finished"):  # between episodes silence is expected
            self.watchdog.disarm()
            self.watchdog_tripped, self.in_episode = False, False
        elif event["event"] == "start":
            self.in_episode = True
            if self.loop is not None:
                self.loop.forget_chunk()  # the runtime forgot it too: the episode's first tick decides
        if self.recording is not None:
            self.guard("recording", lambda: self.recording.on_event(event, msg, self.system_ns()))
        if self.viz is not None:
            self.guard("rerun", lambda: self.viz.on_event(event))
        if event["event"] == "end":
            self.publish_diagnostics()

    def serve_observation(self, msg: JointState) -> None:
        received = time.perf_counter_ns()
        if self.state != "active":
            self.runtime.counts["ignored_inactive"] += 1
            return
        if not self.enabled or self.too_old(msg):
            stamp, _ = self.runtime.parse(msg)  # still validated: a bad message is counted, not answered
            self.last_obs_stamp = stamp
            self.send_hold("disabled_holds" if not self.enabled else "stale_observations", stamp)
            return
        try:
            answer = self.runtime.answer(msg)
        except conversions.MessageRejected as e:
            self.reject("observation", e)
            if isinstance(e, NonFiniteDecision):  # the bag keeps the state that produced it
                self.record(topics.OBSERVATION, msg)
            return
        self.last_obs_stamp = answer.stamp_ns
        if answer.repeated:
            self.publish_commands(self.commands.decision(answer, self.runtime.dt_ns))
            return
        self.send_decision(answer, msg, received)

    def serve_tick(self) -> None:
        """A due control tick (spec mode): a decision if the running chunk needs a successor, then its command."""
        started = time.perf_counter_ns()
        deciding = self.state == "active" and self.enabled and self.in_episode is not False
        tick = self.loop.tick(self.now_ns(), time.monotonic_ns(), round(self.params.max_observation_age * 1e9),
                              round(self.params.observation_wait * 1e9), deciding)
        if tick is None or self.state != "active":
            return
        if tick.rejected is not None:
            self.reject("observation", tick.rejected)
        commands = self.commands.tick(tick.stamp_ns, tick.action, self.runtime.dt_ns)
        if tick.answer is None:
            self.publish_commands(commands)
            return
        self.last_obs_stamp = tick.stamp_ns
        observed = conversions.observation_msg(tick.observation, self.runtime.expected_labels, tick.stamp_ns)
        self.send_decision(tick.answer, observed, started, commands)

    def send_decision(self, answer, observed: JointState, received_ns: int, tick_commands=()) -> None:
        """A new decision's commands (and the tick's, with a spec), then the watchdog, the trace, the bag, the views."""
        wait_s = self.params.min_decision_ms / 1e3 - (time.perf_counter_ns() - received_ns) / 1e9
        if wait_s > 0:
            time.sleep(wait_s)
        self.publish_commands([*self.commands.decision(answer, self.runtime.dt_ns), *tick_commands])
        if self.in_episode is not False:
            self.watchdog.fresh(time.monotonic_ns())  # waiting for the next state starts now
        self.watchdog_tripped = False
        self.publish_decision(answer, observed, time.perf_counter_ns() - received_ns)

    def publish_commands(self, messages: list) -> None:
        for topic, msg in messages:
            self.command_pubs[topic].publish(msg)

    def publish_decision(self, answer, msg: JointState, latency_ns: int) -> None:
        """After the chunk is out: latency, trace, markers, bag and Rerun (none of it delays the chunk)."""
        self.runtime.latency.add(latency_ns)
        trace = {**answer.trace, topics.LATENCY: Float32(data=latency_ns / 1e6)}
        for topic, m in trace.items():
            (self.latency_pub if topic == topics.LATENCY else self.trace_pubs[topic]).publish(m)
        for topic, m in ((topics.OBSERVATION, msg), (topics.ACTION_CHUNK, answer.chunk), *trace.items()):
            self.record(topic, m)
        if self.params.markers:
            self.guard("markers", lambda: self.marker_pub.publish(self.markers(answer)))
        if self.viz is not None:
            self.guard("rerun", lambda: self.viz.on_decision(answer.stamp_ns, answer.obs, answer.decision,
                                                            latency_ns / 1e6))

    def serve_enable(self, enabled: bool) -> str:
        was, self.enabled = self.enabled, bool(enabled)
        if was and not self.enabled and self.state == "active":
            self.send_hold("disabled_holds")
        self.watchdog.disarm()
        note = "" if self.state == "active" else f" (the node is {self.state}: no decisions until active)"
        return ("enabled" if self.enabled else "disabled: hold chunks, no decisions") + note

    def serve_reset(self) -> str:
        if self.runtime is None:
            return f"the node is {self.state}: nothing to reset"
        self.runtime.forget_episode()
        if self.loop is not None:
            self.loop.restart()
        self.watchdog.disarm()
        self.watchdog_tripped, self.last_obs_stamp, self.in_episode = False, None, None
        return f"episode state cleared; seed {self.runtime.seed} until the next start event"

    # ---- safety ----
    def too_old(self, msg: JointState) -> bool:
        if self.params.max_observation_age <= 0:
            return False
        age_ns = self.now_ns() - conversions.stamp_to_ns(msg.header.stamp)
        return age_ns > self.params.max_observation_age * 1e9

    def observation_timeout_ns(self) -> int:
        return watchdog_timeout_ns(self.params.observation_timeout, self.runtime.policy.horizon, self.runtime.dt_ns)

    def control_poll_period(self) -> float:
        """How often the steady clock looks whether a control tick is due: a tenth of the period (5 ms at 20 Hz)."""
        return self.runtime.dt_ns / 10e9

    def watchdog_period(self) -> float:
        """A twentieth of the timeout (5-25 ms): the hold goes out well within one control period of it."""
        return min(max(self.observation_timeout_ns() / 20e9, 0.005), 0.025)

    def check_watchdog(self) -> None:
        if self.state != "active" or not self.enabled:
            return
        self.watchdog.timeout_ns = self.observation_timeout_ns()
        silence = self.watchdog.check(time.monotonic_ns())
        if silence is not None:
            self.watchdog_tripped = True
            self.send_hold("watchdog_holds", silence_ms=silence / 1e6)
            self.get_logger().warn(f"no fresh observation for {silence / 1e6:.0f} ms: sent a hold chunk")
            self.publish_diagnostics()

    def send_hold(self, reason: str, stamp_ns: int | None = None, silence_ms: float | None = None) -> None:
        """One hold (the zero action: each command interface's stay) answering `stamp_ns` (default: the last
        observation's, or the last decision's tick)."""
        if self.runtime is None:
            return
        stamp = stamp_ns if stamp_ns is not None else (self.last_obs_stamp or 0)
        hold_chunk = self.runtime.hold(stamp, reason)
        if self.loop is not None:
            self.loop.forget_chunk()
        self.guard("hold", lambda: self.publish_commands(self.commands.hold(stamp, hold_chunk, self.runtime.dt_ns)))
        info = {"reason": reason.removesuffix("_holds").removesuffix("_observations"), "stamp_ns": stamp,
                **({"silence_ms": round(silence_ms, 3)} if silence_ms is not None else {})}
        hold = String(data=json.dumps(info))
        self.hold_pub.publish(hold)
        self.record(topics.HOLD, hold)

    # ---- helpers ----
    def markers(self, answer) -> MarkerArray:
        d = answer.decision
        start = effector_from_observation(self.runtime.expected_labels, answer.obs)
        paths = decision_paths(np.zeros(3) if start is None else start, d.proposals, d.q_values, d.selected,
                               answer.sent, np.full(3, ACTION_POSITION_SCALE_M))
        return proposal_markers(paths, self.params.marker_frame, answer.chunk.header.stamp)

    def now_ns(self) -> int:
        """The node's clock: the sim clock under use_sim_time (freshness and control ticks follow it)."""
        return self.get_clock().now().nanoseconds

    @staticmethod
    def system_ns() -> int:
        """Wall time for bag log times and diagnostics stamps: they go on while a simulation pauses."""
        return time.time_ns()

    def steady_timer(self, period_s: float, callback):
        return self.create_timer(period_s, callback, clock=self.steady)

    def record(self, topic: str, msg) -> None:
        if self.recording is not None:
            self.guard("recording", lambda: self.recording.write(topic, msg, self.system_ns()))

    def log_latency(self) -> None:
        lat = self.runtime.latency.summary() if self.runtime is not None else {"count": 0}
        if lat["count"]:
            self.get_logger().info(f"latency over {lat['count']} chunks: p50 {lat['p50_ms']} ms, "
                                   f"p99 {lat['p99_ms']} ms, max {lat['max_ms']} ms")

    def node_state(self) -> NodeState:
        rt = self.runtime
        if rt is None:
            return NodeState(self.state, self.enabled, {}, {"count": 0}, 0.0, self.configure_error)
        extra = {**rt.settings(), "observation_timeout_ms": self.observation_timeout_ns() / 1e6}
        if self.loop is not None:
            extra.update(observation_spec=self.params.observation_spec, command_interface=self.params.command_interface)
        return NodeState(self.state, self.enabled, dict(rt.counts), rt.latency.summary(), rt.dt_ns / 1e6,
                         watchdog_tripped=self.watchdog_tripped, limits=rt.limits.describe(),
                         recording=self.params.record_dir if self.recording is not None else "", extra=extra)

    def publish_diagnostics(self) -> None:
        hardware = self.runtime.policy.env if self.runtime is not None else "policy_node"
        statuses = self.health.statuses(self.node_state())
        self.diag_pub.publish(conversions.diagnostics_array(statuses, hardware, self.system_ns()))

    def close(self) -> None:
        """Process exit (SIGINT/SIGTERM): a hold if active, then the bag and the view closed cleanly."""
        self.guard("hold", lambda: self.hold_if_active("shutdown_holds"))
        self.close_outputs()


def main(args=None) -> int:
    from rclpy.exceptions import InvalidParameterTypeException

    from preflow_ros.interface.params import ParameterError
    from preflow_ros.interface.spin import run_node

    # Only a bad start-up parameter (autostart, diagnostics_period, a value of the wrong type) stops the
    # process; everything configure checks leaves it running, unconfigured, with the reason logged.
    return run_node(lambda: PolicyNode(topics.qos_profiles()), "policy_node",
                    (ParameterError, InvalidParameterTypeException), args)


if __name__ == "__main__":
    sys.exit(main())
