"""`policy_node`: serves a PReFlow checkpoint on `observation` -> `action_chunk` as a managed (lifecycle) node.

    policy_node                                     # embedded default policy, autostart: configured and active
    policy_node --ros-args -p checkpoint:=runs/preflow/checkpoint -p num_proposals:=8 -p record_dir:=bags/run1
    policy_node --ros-args -p autostart:=false      # wait for a supervisor's configure / activate
    policy_node --ros-args -p observation_spec:=my_robot.yaml -p command_interface:=twist -p use_sim_time:=true

Observations: `flat` (the default) answers each message on `observation` as it comes; with an observation spec
(`preflow_ros.interface.observation_spec`) the node reads standard topics and decides on its own control clock
when the running chunk needs a successor (`preflow_ros.control_loop`). Commands: `command_interface` picks the
adapter (`preflow_ros.interface.commands`): the chunk itself, a twist or a pose per tick, or a joint trajectory.

States (docs/ros.md): *configure* loads and warms up the policy, checks the motion limits and opens
recording; *activate* starts answering observations; *deactivate* sends one hold chunk and stops;
*cleanup* releases the policy and closes the open bag; *shutdown* from any state. A failed configure
leaves the node unconfigured with the reason logged and in diagnostics. Parameters can be changed
while unconfigured and take effect at the next configure.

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
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, Float32MultiArray, String
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import MarkerArray

from preflow_ros.interface import conversions as cv
from preflow_ros.interface import topics as tp
from preflow_ros.interface.commands import INTERFACES
from preflow_ros.interface.guard import CallbackGuard
from preflow_ros.interface.params import Param, declare, read
from preflow_ros.node_health import HealthReport, NodeState
from preflow_ros.policy_runtime import NonFiniteDecision
from preflow_ros.safety import Watchdog
from preflow_ros.viz.decision_paths import ACTION_POSITION_SCALE_M, decision_paths, effector_from_observation
from preflow_ros.viz.markers import proposal_markers
from trainer.config import PRECISIONS, SELECTIONS

PARAMS = (
    Param("checkpoint", "", "a shipped policy's name (preflow eval --list-policies) or a checkpoint directory; "
                            "'' = the embedded default policy"),
    Param("num_proposals", 0, "K behavior proposals per decision; 0 = the checkpoint's", min=0),
    Param("delta", -1.0, "refinement scale override (FEdit: the edit scale); negative = the checkpoint's"),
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
    Param("stats_period", 10.0, "seconds between latency log lines", min=0.1),
    Param("execution", "naive", "chunk overlap under inference delay (docs/realtime.md): naive answers each "
                                "observation as it is; replace / rtc start the chunk with the actions that run "
                                "while it is computed and continue them (run the bridge with request_lead = d)",
          choices=("naive", "replace", "rtc")),
    Param("inference_delay", -1, "replace/rtc: control steps d from an observation to its chunk's first "
                                 "executable point; -1 = this node's p99 decision latency in steps", min=-1),
    Param("min_decision_ms", 0.0, "publish no sooner than this after an observation arrives: emulates a slower "
                                  "computer for tests and demos (blocks this node's executor meanwhile)", min=0.0),
    Param("observation_timeout", 0.0, "seconds without a fresh observation inside an episode before one hold "
                                      "chunk is sent (watchdog); 0 = two chunk lengths (2 h dt: 0.5 s at 20 Hz, "
                                      "h = 5); negative = off", min=-1.0),
    Param("max_observation_age", 0.0, "seconds: an observation stamped further in the past than this (by the "
                                      "node's clock; use_sim_time follows /clock) is answered with a hold; 0 = off",
          min=0.0),
    Param("action_lower", None, "per-dimension lower bounds of sent actions (one value or one per dimension); "
                                "unset = the checkpoint's action bounds", numbers=True),
    Param("action_upper", None, "per-dimension upper bounds of sent actions; unset = the checkpoint's", numbers=True),
    Param("max_action_change", None, "bound on |a_k - a_(k-1)| between consecutive sent actions, inside a chunk "
                                     "and across the switch (one value or one per dimension); unset = none",
          numbers=True),
    Param("observation_spec", "flat", "where the observation comes from: flat (the whole vector in one JointState on "
                                      "observation, one decision per message), standard (the sim bridge's standard "
                                      "topics) or a spec YAML file (docs/ros.md#on-your-robot): decisions on the "
                                      "node's control clock"),
    Param("command_interface", "chunk", "what a decision is sent as: chunk (JointTrajectory of actions, per "
                                        "decision), twist / pose (TwistStamped / PoseStamped per control tick, "
                                        "gripper on command/gripper), joint_trajectory (absolute joint positions "
                                        "per decision); all but chunk need an observation_spec", choices=INTERFACES),
    Param("command_frame", "world", "frame_id of twist commands (OGBench's actions move the effector in the world "
                                    "frame: the robot base at the origin)"),
    Param("observation_wait", 0.01, "with a spec: seconds a deciding tick waits for every stamped source to reach "
                                    "the tick's time before it decides on the newest it has (lockstep: a simulator's "
                                    "state and clock arrive in either order)", min=0.0),
    Param("markers", True, "publish policy/proposal_markers (visualization_msgs/MarkerArray) per decision"),
    Param("marker_frame", "world", "frame_id of the markers (OGBench's world frame: the robot base at the origin)"),
    Param("autostart", True, "configure and activate on start (as a lifecycle manager would)", fixed=True),
    Param("diagnostics_period", 1.0, "seconds between diagnostics messages (every state)", min=0.05, fixed=True),
)
FIXED = {spec.name for spec in PARAMS if spec.fixed}


class PolicyNode(LifecycleNode):
    def __init__(self, qos: dict):
        super().__init__("policy_node")
        self.guard_change_state()
        self.qos = qos
        self.p = declare(self, PARAMS, read_only=False, validate=False)  # validated at configure
        self.add_on_set_parameters_callback(self.on_set_parameters)
        self.state, self.configure_error, self.enabled = "unconfigured", "", True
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
        self.diag_pub = self.create_publisher(DiagnosticArray, tp.DIAGNOSTICS, **tp.entity_qos(qos[tp.DIAGNOSTICS]))
        self.create_service(SetBool, tp.ENABLE_SERVICE, self.on_enable)
        self.create_service(Trigger, tp.RESET_SERVICE, self.on_reset)
        self.steady_timer(self.p.diagnostics_period, lambda: self.guard("diagnostics", self.publish_diagnostics))
        if self.p.autostart and self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
            self.trigger_activate()

    # ---- lifecycle transitions ----
    def on_configure(self, state) -> TransitionCallbackReturn:
        try:
            self.p = read(self, PARAMS)
            self.runtime = self.load_runtime()
            self.make_control()
            self.recording = self.make_recording()
            self.viz = self.make_viz()
            self.create_interface()
        except Exception as e:  # noqa: BLE001 - any failure leaves the node unconfigured, alive, with the reason
            self.configure_error = f"{type(e).__name__}: {e}" if not isinstance(e, ValueError) else str(e)
            self.get_logger().error(f"configure failed, staying unconfigured: {self.configure_error}")
            self.release()
            return TransitionCallbackReturn.FAILURE
        self.configure_error, self.state = "", "inactive"
        pol = self.runtime.policy
        self.get_logger().info(f"configured {self.p.checkpoint or 'the embedded policy'} ({pol.env}): "
                               f"K={pol.num_proposals} selection={pol.selection} {pol.agent.summary()}; "
                               f"observation {self.p.observation_spec}, commands {self.p.command_interface}")
        return super().on_configure(state)

    def on_activate(self, state) -> TransitionCallbackReturn:
        self.state, self.watchdog_tripped = "active", False
        self.watchdog.disarm()  # armed by the first fresh observation
        if self.loop is not None:
            self.loop.restart()
        return super().on_activate(state)

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self.send_hold("deactivate_holds")  # while the publisher is still active
        self.state = "inactive"
        self.watchdog.disarm()
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self.release()
        return super().on_cleanup(state)

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        if self.state == "active":
            self.send_hold("shutdown_holds")
        self.release()
        self.state = "finalized"
        return super().on_shutdown(state)

    def on_error(self, state) -> TransitionCallbackReturn:
        self.get_logger().error("a transition raised; releasing everything and returning to unconfigured")
        self.release()
        return TransitionCallbackReturn.SUCCESS

    def on_set_parameters(self, params) -> SetParametersResult:
        fixed = [p.name for p in params if p.name in FIXED]
        if fixed:
            return SetParametersResult(successful=False, reason=f"{fixed} are read at start-up only")
        if self.state != "unconfigured":
            return SetParametersResult(successful=False, reason=f"the node is {self.state}: parameters take "
                                                                "effect at configure (deactivate, cleanup, set, "
                                                                "configure)")
        return SetParametersResult(successful=True)

    def guard_change_state(self) -> None:
        """rclpy's ~/change_state raises out of the executor for a transition the current state does not
        have (activate while unconfigured: a supervisor's ordinary mistake), which would end the process.
        Answered here as rclcpp does: success = false, the node as it was."""
        from rclpy._rclpy_pybind11 import RCLError

        service = self._service_change_state
        original = service.callback

        def change_state(request, response):
            try:
                return original(request, response)
            except RCLError as e:
                self.get_logger().warn(f"refused transition {request.transition.id} "
                                       f"{request.transition.label!r} in state {self.state}: {e}")
                response.success = False
                return response

        service.callback = change_state

    # ---- construction (configure) and release (cleanup) ----
    def load_runtime(self):
        import torch

        from preflow_ros.policy_runtime import PolicyRuntime
        from preflow_ros.safety import limits_for
        from trainer.policy import Policy

        if self.p.torch_threads:
            torch.set_num_threads(self.p.torch_threads)
        policy = Policy.load(self.p.checkpoint or None, device=self.p.device,
                             num_proposals=self.p.num_proposals or None, selection=self.p.selection or None,
                             delta=self.p.delta if self.p.delta >= 0 else None, precision=self.p.precision)
        limits = limits_for(policy, vars(self.p))
        return PolicyRuntime(policy, self.p.seed, self.p.strict_labels, warn=self.get_logger().warn,
                             execution=self.p.execution, inference_delay=self.p.inference_delay, limits=limits)

    def make_control(self) -> None:
        """The observation spec (validated against the checkpoint), its control loop, and the command adapter."""
        from preflow_ros.control_loop import ControlLoop
        from preflow_ros.interface.commands import make_commands
        from preflow_ros.interface.observation_spec import ObservationAssembler, load_spec

        pol = self.runtime.policy
        self.spec = load_spec(self.p.observation_spec, pol.env, pol.obs_dim)
        assembler = ObservationAssembler(self.spec) if self.spec is not None else None
        self.commands = make_commands(self.p.command_interface, self.spec, pol.action_dim, self.p.command_frame,
                                      assembler.messages if assembler is not None else {})
        self.loop = ControlLoop(self.runtime, assembler) if assembler is not None else None

    def make_recording(self):
        if not self.p.record_dir:
            return None
        try:
            from preflow_ros.bags.writer import EpisodeRecorder, make_run_meta
        except ImportError as e:
            self.get_logger().error(f"record_dir is set but the recorder is unavailable ({e}); not recording")
            return None
        from preflow_ros.bags.recording import EpisodeRecording

        params = {spec.name: getattr(self.p, spec.name) for spec in PARAMS}
        recorder = EpisodeRecorder(Path(self.p.record_dir), make_run_meta(self.p.checkpoint or None, params),
                                   flush_interval_s=self.p.record_flush_period)
        return EpisodeRecording(recorder, self.runtime.policy.env)

    def make_viz(self):
        """The Rerun view (scene built now, before the first decision), or None when off or unavailable."""
        if self.p.rerun_mode == "off":
            return None
        try:
            from preflow_ros.viz.rerun_viz import open_live_view
        except ImportError as e:
            self.get_logger().error(f"rerun_mode={self.p.rerun_mode} but rerun_viz is unavailable ({e})")
            return None
        path = self.p.rerun_path or str(Path(self.p.record_dir or ".") / "preflow.rrd")
        view = open_live_view(self.p.rerun_mode, path, task=self.runtime.policy.env)
        if view.scene_error:
            self.get_logger().warn(view.scene_error)
        return view

    def create_interface(self) -> None:
        qos, add = self.qos, self.entities.append

        def publisher(kind, topic):  # lifecycle: publishes only while active (a hold on deactivate goes out first)
            pub = self.create_lifecycle_publisher(kind, topic, **tp.entity_qos(qos[topic]))
            add(("publisher", pub))
            return pub

        def subscription(kind, topic, callback, profile, entity_id=None):
            add(("subscription", self.create_subscription(kind, topic, callback, **tp.entity_qos(profile, entity_id))))

        self.command_pubs = {topic: publisher(cv.message_class(kind), topic)
                             for topic, kind in self.commands.topics.items()}
        self.trace_pubs = {t: publisher(Float32MultiArray, t) for t in (tp.PROPOSALS, tp.Q_VALUES, tp.REFINEMENT,
                                                                        tp.LIMITS)}
        self.latency_pub = publisher(Float32, tp.LATENCY)
        self.hold_pub = publisher(String, tp.HOLD)
        self.marker_pub = publisher(MarkerArray, tp.PROPOSAL_MARKERS)
        # The executor serves ready subscriptions in creation order and the bridge delivers (acked)
        # a start event before the episode's first observation: the seed is applied before answering.
        # The bridge's step topics are for the bags; rewards also feed the Rerun view.
        for topic, kind, callback in ((tp.JOINT_STATES, JointState, None), (tp.REWARD, Float32, self.on_reward),
                                      (tp.EXECUTED_ACTION, JointState, None)):
            if self.recording is not None or (callback is not None and self.viz is not None):
                subscription(kind, topic, callback or (lambda m, t=topic: self.record(t, m)), qos[f"{topic}:record"],
                             "record")
        if self.recording is not None:
            add(("timer", self.steady_timer(0.1, lambda: self.guard("recording",
                                                                     lambda: self.recording.poll(self.system_ns())))))
        subscription(String, tp.EPISODE_EVENT, self.on_event, qos[tp.EPISODE_EVENT])
        if self.loop is None:
            subscription(JointState, tp.OBSERVATION, self.on_observation, qos[tp.OBSERVATION])
        else:
            from preflow_ros.interface.observation_spec import MESSAGE_TYPES

            for topic, kind in self.spec.sources.items():
                subscription(cv.message_class(MESSAGE_TYPES[kind]), topic, lambda m, t=topic: self.on_source(t, m),
                             tp.sensor_qos())
            poll = self.steady_timer(self.control_poll_period(), lambda: self.guard("control", self.serve_tick))
            add(("timer", poll))
        add(("timer", self.steady_timer(self.p.stats_period, self.log_latency)))
        add(("timer", self.steady_timer(self.watchdog_period(), lambda: self.guard("watchdog", self.check_watchdog))))

    def release(self) -> None:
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
        self.state, self.watchdog_tripped, self.last_obs_stamp, self.in_episode = "unconfigured", False, None, None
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
        self.record(tp.REWARD, msg)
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
        except cv.MessageRejected as e:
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
        except cv.MessageRejected as e:
            self.reject("observation", e)
            if isinstance(e, NonFiniteDecision):  # the bag keeps the state that produced it
                self.record(tp.OBSERVATION, msg)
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
        tick = self.loop.tick(self.now_ns(), time.monotonic_ns(), round(self.p.max_observation_age * 1e9),
                              round(self.p.observation_wait * 1e9), deciding)
        if tick is None or self.state != "active":
            return
        if tick.rejected is not None:
            self.reject("observation", tick.rejected)
        commands = self.commands.tick(tick.stamp_ns, tick.action, self.runtime.dt_ns)
        if tick.answer is None:
            self.publish_commands(commands)
            return
        self.last_obs_stamp = tick.stamp_ns
        observed = cv.observation_msg(tick.observation, self.runtime.expected_labels, tick.stamp_ns)
        self.send_decision(tick.answer, observed, started, commands)

    def send_decision(self, answer, observed: JointState, received_ns: int, tick_commands=()) -> None:
        """A new decision's commands (and the tick's, with a spec), then the watchdog, the trace, the bag, the views."""
        wait_s = self.p.min_decision_ms / 1e3 - (time.perf_counter_ns() - received_ns) / 1e9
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
        trace = {**answer.trace, tp.LATENCY: Float32(data=latency_ns / 1e6)}
        for topic, m in trace.items():
            (self.latency_pub if topic == tp.LATENCY else self.trace_pubs[topic]).publish(m)
        for topic, m in ((tp.OBSERVATION, msg), (tp.ACTION_CHUNK, answer.chunk), *trace.items()):
            self.record(topic, m)
        if self.p.markers:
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
        if self.p.max_observation_age <= 0:
            return False
        age_ns = self.now_ns() - cv.stamp_to_ns(msg.header.stamp)
        return age_ns > self.p.max_observation_age * 1e9

    def observation_timeout_ns(self) -> int:
        if self.p.observation_timeout < 0:
            return 0
        if self.p.observation_timeout > 0:
            return int(self.p.observation_timeout * 1e9)
        return 2 * self.runtime.policy.horizon * self.runtime.dt_ns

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
        self.record(tp.HOLD, hold)

    # ---- helpers ----
    def markers(self, answer) -> MarkerArray:
        d = answer.decision
        start = effector_from_observation(self.runtime.expected_labels, answer.obs)
        paths = decision_paths(np.zeros(3) if start is None else start, d.proposals, d.q_values, d.selected,
                               answer.sent, np.full(3, ACTION_POSITION_SCALE_M))
        return proposal_markers(paths, self.p.marker_frame, answer.chunk.header.stamp)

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
            extra.update(observation_spec=self.p.observation_spec, command_interface=self.p.command_interface)
        return NodeState(self.state, self.enabled, dict(rt.counts), rt.latency.summary(), rt.dt_ns / 1e6,
                         watchdog_tripped=self.watchdog_tripped, limits=rt.limits.describe(),
                         recording=self.p.record_dir if self.recording is not None else "", extra=extra)

    def publish_diagnostics(self) -> None:
        hardware = self.runtime.policy.env if self.runtime is not None else "policy_node"
        statuses = self.health.statuses(self.node_state())
        self.diag_pub.publish(cv.diagnostics_array(statuses, hardware, self.system_ns()))

    def close(self) -> None:
        """Process exit (SIGINT/SIGTERM): a hold if active, then the bag and the view closed cleanly."""
        if self.state == "active":
            self.guard("hold", lambda: self.send_hold("shutdown_holds"))
        self.close_outputs()


def main(args=None) -> int:
    from rclpy.exceptions import InvalidParameterTypeException

    from preflow_ros.interface.params import ParameterError
    from preflow_ros.interface.spin import run_node

    # Only a bad start-up parameter (autostart, diagnostics_period, a value of the wrong type) stops the
    # process; everything configure checks leaves it running, unconfigured, with the reason logged.
    return run_node(lambda: PolicyNode(tp.qos_profiles()), "policy_node",
                    (ParameterError, InvalidParameterTypeException), args)


if __name__ == "__main__":
    sys.exit(main())
