"""`sim_bridge`: an OGBench single-task env speaking the PReFlow ROS interface (docs/design.md).

    sim_bridge --ros-args --params-file config/sim_bridge.yaml -p mode:=realtime
    sim_bridge --ros-args -p command_interface:=twist       # driven by TwistStamped commands, as a robot arm

As a robot (docs/ros.md#on-your-robot) it also publishes the sim clock on `/clock` (for `use_sim_time`),
`joint_states` under the arm's own joint names, the effector and cube poses (PoseStamped in `frame_id`) and
the gripper's state, and takes either action chunks or the twist interface (`command_interface`).

Thin adapter: env logic lives in `sim_bridge.episode`, chunk acceptance, twist pairing and the real-time rule
in `sim_bridge.schedule`, message conversion in `preflow_ros.interface.conversions` and `.commands`.
"""
from __future__ import annotations

import sys
import time
from collections import Counter, deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.duration import Duration
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from preflow_ros.interface import commands, conversions, topics
from preflow_ros.interface.guard import CallbackGuard
from preflow_ros.interface.params import Param, declare
from preflow_ros.interface.spin import DISCOVERY_SETTLE_S
from sim_bridge.episode import EpisodeRunner, StepResult
from sim_bridge.schedule import ChunkGate, CommandPairs, RealtimeSchedule, TimedChunk
from trainer.config import TrainConfig
from trainer.field_help import help_of

PARAMS = (
    Param("env", TrainConfig.env, help_of(TrainConfig, "env")),
    Param("mode", "lockstep", "lockstep waits for each chunk (deterministic); realtime steps at the control rate",
          choices=("lockstep", "realtime")),
    Param("seed", 0, "base seed: episode i resets the env with seed + i, as trainer.evaluation does", min=0),
    Param("episodes", 0, "episodes to run by auto-reset (0 = no limit); ~/reset always starts one", min=0),
    Param("auto_reset", True, "start the next episode when one ends, else wait for ~/reset"),
    Param("wait_for_policy", True,
          "start episode 0 only once a policy subscribes to observation and publishes action_chunk"),
    Param("resend_timeout", 1.0, "seconds without an answer before the observation is published again", min=0.05),
    Param("flood_resend_timeout", 0.1,
          "the same, once chunks were rejected since the observation went out (a flood may have pushed the "
          "answer out of the queue)", min=0.01),
    Param("request_lead", 0, "realtime: publish the next observation when this many points are left to run", min=0),
    Param("max_chunk_points", 64, "longest chunk accepted; longer ones are rejected", min=1),
    Param("command_interface", "chunk", "what drives the arm: chunk (action_chunk, JointTrajectory) or twist "
                                        "(command/twist TwistStamped + command/gripper per control tick)",
          choices=("chunk", "twist")),
    Param("frame_id", "world", "frame of the published poses and of the twists accepted (OGBench's world: the "
                               "robot base at the origin)"),
    Param("publish_clock", True, "publish the sim time on /clock (nodes with use_sim_time follow it)"),
    Param("diagnostics_period", 1.0, "seconds between diagnostics messages", min=0.1),
)
ACK_TIMEOUT = Duration(seconds=2.0)


class SimBridge(Node):
    def __init__(self, qos: dict):
        super().__init__("sim_bridge")
        self.params = declare(self, PARAMS)
        self.runner = EpisodeRunner(self.params.env, self.params.seed)
        self.gate, self.schedule = ChunkGate(), RealtimeSchedule(self.params.request_lead)
        self.counts: Counter = Counter()
        self.guard = CallbackGuard(self.get_logger(), lambda: self.counts)
        self.started = self.late_flagged = False
        self.last_obs_wall = 0.0
        self.policy_seen_at: float | None = None  # when policy_present() first held
        self.rejected_since_obs = 0
        self.episode_holds = 0  # hold ticks of the current episode (realtime), reported in its end event
        self.ends: deque[dict] = deque(maxlen=conversions.MAX_ENDS)  # repeated by the finished event
        def publisher(kind, topic, profile=None):
            return self.create_publisher(kind, topic, **topics.entity_qos(qos[profile or topic]))

        self.obs_pub = publisher(JointState, topics.OBSERVATION)
        self.joints_pub = publisher(JointState, topics.JOINT_STATES)
        self.reward_pub = publisher(Float32, topics.REWARD)
        self.executed_pub = publisher(JointState, topics.EXECUTED_ACTION)
        self.event_pub = publisher(String, topics.EPISODE_EVENT, "episode/event:publisher")
        self.diag_pub = publisher(DiagnosticArray, topics.DIAGNOSTICS)
        self.clock_pub = publisher(Clock, topics.CLOCK) if self.params.publish_clock else None
        # the robot's state in standard messages (manipulation envs): what an observation spec reads
        self.robot_pubs = {}
        if self.runner.robot_state() is not None:
            poses = [topics.EFFECTOR_POSE, *(topics.cube_pose(i) for i in range(self.runner.num_cubes))]
            self.robot_pubs = {t: publisher(PoseStamped, t, topics.EFFECTOR_POSE) for t in poses}
            self.robot_pubs[topics.GRIPPER_STATE] = publisher(JointState, topics.GRIPPER_STATE)
        self.pairs = CommandPairs()
        if self.params.command_interface == "chunk":
            self.command_topic = topics.ACTION_CHUNK
            self.create_subscription(JointTrajectory, topics.ACTION_CHUNK, self.on_chunk,
                                     **topics.entity_qos(qos[topics.ACTION_CHUNK]))
        else:
            self.command_topic = topics.TWIST_COMMAND
            self.create_subscription(TwistStamped, topics.TWIST_COMMAND, self.on_twist,
                                     **topics.entity_qos(qos[topics.TWIST_COMMAND]))
            self.create_subscription(JointState, topics.GRIPPER_COMMAND, self.on_gripper,
                                     **topics.entity_qos(qos[topics.GRIPPER_COMMAND]))
        self.create_service(Trigger, topics.RESET_SERVICE, self.on_reset)
        self.create_timer(0.05, lambda: self.guard("watchdog", self.on_watchdog))
        self.tick_timer = None
        if self.params.mode == "realtime":
            self.tick_timer = self.create_timer(self.runner.dt_ns / conversions.NS,
                                                lambda: self.guard("tick", self.on_tick))
        self.create_timer(self.params.diagnostics_period, self.publish_diagnostics)
        self.get_logger().info(f"{self.runner.task}: {self.params.mode}, base seed {self.params.seed}, "
                               f"dt {self.runner.dt_ns / 1e6:.0f} ms")

    # ---- callbacks (each wrapped by `guard`, preflow_ros/interface/guard.py: nothing raises out of a callback) ----
    def on_chunk(self, msg: JointTrajectory) -> None:
        self.guard("chunk_callback", lambda: self.serve_chunk(msg))

    def serve_chunk(self, msg: JointTrajectory) -> None:
        try:
            stamp, actions = conversions.chunk_from_msg(msg, self.runner.action_dim, self.params.max_chunk_points)
            self.gate.accept(stamp)
        except conversions.MessageRejected as e:
            if e.reason == "duplicate":  # the policy's answer to a re-sent observation: harmless
                self.counts["duplicate_chunks"] += 1
                return
            self.counts[f"rejected_{e.reason}"] += 1
            self.rejected_since_obs += 1
            self.get_logger().warn(f"rejected action chunk: {e}", throttle_duration_sec=1.0)
            return
        self.counts["chunks_accepted"] += 1
        if self.params.mode == "lockstep":
            self.execute(actions)
        else:
            self.schedule.add(TimedChunk(stamp, self.runner.dt_ns, actions))

    def on_twist(self, msg: TwistStamped) -> None:
        self.guard("twist_callback",
                   lambda: self.serve_command("twist", *commands.twist_from_msg(msg, self.params.frame_id)))

    def on_gripper(self, msg: JointState) -> None:
        self.guard("gripper_callback",
                   lambda: self.serve_command("gripper", *commands.gripper_rate_from_msg(msg)))

    def serve_command(self, part: str, stamp: int, value) -> None:
        """Half of a tick's command (the twist interface); the action it makes once the other half is here."""
        pair = self.pairs.add(part, stamp, value)
        if pair is None:
            return
        action = commands.action_from_twist(pair[1]["twist"], pair[1]["gripper"], self.runner.action_scale,
                                       self.runner.dt_ns)
        if self.params.mode == "realtime":
            self.counts["commands_accepted"] += 1
            if stamp < self.runner.stamp_ns:
                self.counts["late_commands"] += 1  # its tick has passed: never applied late
            self.schedule.add(TimedChunk(stamp, self.runner.dt_ns, action[None]))
            return
        try:
            self.gate.accept(stamp)
        except conversions.MessageRejected as e:
            self.counts["duplicate_commands" if e.reason == "duplicate" else f"rejected_{e.reason}"] += 1
            return
        self.counts["commands_accepted"] += 1
        self.execute(action[None])

    def on_reset(self, request, response):
        response.success = False
        response.message = "reset failed (see the bridge's log)"
        return self.guard("reset", lambda: self.serve_reset(response)) or response

    def serve_reset(self, response):
        self.started = True
        if self.runner.active:
            self.end_episode(self.runner.abort(), auto_continue=False)
        self.start_episode()
        response.success = True
        response.message = f"episode {self.runner.episode} seed {self.runner.seed}"
        return response

    def on_watchdog(self) -> None:
        """Starts episode 0 once a policy is there; re-publishes an unanswered observation (and the clock)."""
        if not self.started:
            if not self.params.wait_for_policy or self.policy_settled():
                self.started = True
                self.start_episode()
            return
        waited = time.monotonic() - self.last_obs_wall
        timeout = self.params.flood_resend_timeout if self.rejected_since_obs else self.params.resend_timeout
        if self.runner.active and self.gate.pending_ns is not None and waited > timeout:
            self.counts["resends"] += 1  # lost in discovery, or the policy rejected it; same state in lockstep
            self.publish_observation()
            self.advance_clock()

    def on_tick(self) -> None:
        if not self.runner.active:
            return
        action = self.schedule.action_at(self.runner.stamp_ns)
        if action is None:
            action = np.zeros(self.runner.action_dim)  # hold: see sim_bridge.schedule
            self.counts["hold_ticks"] += 1
            self.episode_holds += 1
            if self.params.command_interface == "chunk" and self.gate.pending_ns is not None and not self.late_flagged:
                self.counts["late_chunks"] += 1
                self.late_flagged = True
        step = self.runner.step(action)
        self.publish_step(step)
        if step.done:
            self.end_episode(self.runner.outcome())
            return
        if self.params.command_interface == "twist" or (self.gate.pending_ns is None and
                                                   self.schedule.needs_observation(self.runner.stamp_ns)):
            self.publish_observation()
        self.advance_clock()

    # ---- episode flow ----
    def policy_present(self) -> bool:
        """Someone reads the state (the flat observation or the standard topics) and publishes commands."""
        readers = (self.obs_pub, self.joints_pub, *self.robot_pubs.values())
        return any(p.get_subscription_count() for p in readers) and self.count_publishers(self.command_topic) > 0

    def policy_settled(self) -> bool:
        """The policy is there and has had DISCOVERY_SETTLE_S to discover this bridge as well: otherwise the
        first observation can be dropped by a reader that has not matched us yet, and episode 0 holds until
        it is resent (`preflow_ros/interface/spin.py`)."""
        if not self.policy_present():
            self.policy_seen_at = None
            return False
        if self.policy_seen_at is None:
            self.policy_seen_at = time.monotonic()
        return time.monotonic() - self.policy_seen_at >= DISCOVERY_SETTLE_S

    def start_episode(self) -> None:
        event = self.runner.start()
        self.gate.clear()
        self.schedule.clear()
        self.pairs.clear()
        self.episode_holds = 0
        self.publish_event(event)
        self.publish_step(self.runner.initial_step(), reward=False)
        self.publish_observation()
        self.advance_clock()
        if self.tick_timer is not None:
            # The first tick comes one full period after the first observation, as in every later
            # episode: episode 0 starts from the watchdog, off the tick phase, and after the first
            # event's acknowledgement, which can take longer than a period.
            self.tick_timer.reset()
        self.get_logger().info(f"episode {event['episode']} started (seed {event['seed']})")

    def execute(self, actions: np.ndarray) -> None:
        for step in self.runner.execute(actions):
            self.publish_step(step)
        if self.runner.active:
            self.publish_observation()
            self.advance_clock()
        else:
            self.end_episode(self.runner.outcome())

    def end_episode(self, outcome, auto_continue: bool = True) -> None:
        self.gate.clear()
        self.counts["episodes"] += 1
        end = outcome.as_event(self.runner.task, self.runner.stamp_ns)
        if self.params.mode == "realtime":
            end["hold_ticks"] = self.episode_holds
        self.publish_event(end)
        self.ends.append(end)
        self.get_logger().info(f"episode {outcome.episode} ended: success={outcome.success} "
                               f"return={outcome.ret:.1f} length={outcome.length}")
        budget_left = self.params.episodes == 0 or self.runner.episode + 1 < self.params.episodes
        if auto_continue and self.params.auto_reset and budget_left:
            self.start_episode()
        elif auto_continue and not budget_left:
            self.publish_event({"event": "finished", "episodes": self.runner.episode + 1, "task": self.runner.task,
                                "ends": list(self.ends)})

    # ---- publishing ----
    def publish_observation(self) -> None:
        stamp = self.runner.stamp_ns
        self.gate.published(stamp)
        self.last_obs_wall, self.late_flagged, self.rejected_since_obs = time.monotonic(), False, 0
        self.obs_pub.publish(conversions.observation_msg(self.runner.obs, self.runner.labels, stamp))

    def advance_clock(self) -> None:
        """/clock to the state just published (after it: a node on sim time that sees its clock at t has the state
        at t on its way; the policy node waits for it before deciding, preflow_ros/control_loop.py)."""
        if self.clock_pub is not None:
            self.clock_pub.publish(conversions.clock_msg(self.runner.stamp_ns))

    def publish_step(self, step: StepResult, reward: bool = True) -> None:
        self.joints_pub.publish(conversions.joint_state_msg(self.runner.joint_names, step.qpos, step.qvel,
                                                            step.stamp_ns))
        if step.robot is not None and self.robot_pubs:
            self.publish_robot(step.robot, step.stamp_ns)
        if step.action is not None:
            self.executed_pub.publish(conversions.joint_state_msg(self.runner.action_labels, step.action, [],
                                                         step.start_stamp_ns))
        if reward:
            self.reward_pub.publish(Float32(data=step.reward))

    def publish_robot(self, robot, stamp_ns: int) -> None:
        frame = self.params.frame_id
        effector = conversions.pose_msg(robot.effector_pos, robot.effector_quat, frame, stamp_ns)
        self.robot_pubs[topics.EFFECTOR_POSE].publish(effector)
        gripper = conversions.gripper_state_msg(robot.gripper_opening, robot.gripper_contact, stamp_ns)
        self.robot_pubs[topics.GRIPPER_STATE].publish(gripper)
        for i, (position, quat) in enumerate(robot.cubes):
            self.robot_pubs[topics.cube_pose(i)].publish(conversions.pose_msg(position, quat, frame, stamp_ns))

    def publish_event(self, event: dict) -> None:
        self.event_pub.publish(conversions.event_msg(event))
        # Delivered before the next observation goes out: the policy must reseed before it answers.
        # (The publisher keeps only the latest event, so this also keeps the next from replacing it.)
        if not self.event_pub.wait_for_all_acked(ACK_TIMEOUT):
            self.counts["event_ack_timeouts"] += 1

    def publish_diagnostics(self) -> None:
        values = {"mode": self.params.mode, "command_interface": self.params.command_interface,
                  "episode": self.runner.episode, **dict(sorted(self.counts.items()))}
        warn = any(k.startswith("rejected_") for k in self.counts)
        self.diag_pub.publish(conversions.diagnostics_msg("sim_bridge", self.runner.task, values,
                                                 self.get_clock().now().nanoseconds, warn))


def main(args=None) -> int:
    from preflow_ros.interface.params import ParameterError
    from preflow_ros.interface.spin import run_node
    from trainer.envs import UnknownEnvError

    return run_node(lambda: SimBridge(topics.qos_profiles()), "sim_bridge", (ParameterError, UnknownEnvError), args)


if __name__ == "__main__":
    sys.exit(main())
