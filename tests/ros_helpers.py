"""Helpers for tests that run the real nodes as processes on a private localhost ROS graph.

    with RosGraph(tmp_path) as g:
        g.start("sim_bridge", episodes=2)
        g.start("policy_node", checkpoint=str(ckpt))
        chunks = g.probe.collect("action_chunk", JointTrajectory)
        assert g.probe.spin_until(lambda: g.probe.finished(), timeout=60)

No mocks: real rclpy over Fast DDS, real torch and MuJoCo in the node processes (torch pinned to
one thread, as the machine has two cores). Each graph leases its own ROS_DOMAIN_ID.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from preflow_ros import conversions as cv
from preflow_ros import topics as tp
from preflow_ros.processes import DomainLease, localhost_env, start_node, stop_node

ENV = "cube-single-play-singletask-task1-v0"


def tiny_checkpoint(path: Path, num_proposals: int = 4, seed: int = 0) -> Path:
    """A random-init PReFlow checkpoint with small networks (fast decisions, real code path)."""
    import torch

    from trainer.agents.preflow import PReFlowAgent
    from trainer.checkpoint import save_checkpoint
    from trainer.config import AgentConfig

    torch.manual_seed(seed)
    cfg = AgentConfig(hidden=(32, 32), num_critics=2, flow_steps=3, num_proposals=num_proposals)
    return save_checkpoint(path, PReFlowAgent(28, 5, cfg), env=ENV, step=0)


class Probe:
    """The test's own rclpy node on the graph: collects messages, publishes bad ones."""

    def __init__(self, context):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.node = rclpy.create_node("test_probe", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.qos = tp.qos_profiles()
        self.events: list[dict] = []
        self.diagnostics: dict[str, dict] = {}
        self._publishers: dict = {}
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import String

        self.node.create_subscription(String, tp.EPISODE_EVENT, self._on_event, self.qos[tp.EPISODE_EVENT])
        self.node.create_subscription(DiagnosticArray, tp.DIAGNOSTICS,
                                      lambda m: self.diagnostics.update(cv.diagnostics_values(m)), 10)

    def _on_event(self, msg) -> None:
        try:
            self.events.append(cv.event_from_msg(msg))
        except cv.MessageRejected:
            pass  # the robustness tests publish bad events on purpose

    def collect(self, topic: str, msg_type, depth: int = 1000) -> list:
        from rclpy.qos import QoSProfile

        got: list = []
        self.node.create_subscription(msg_type, topic, got.append, QoSProfile(depth=depth))
        return got

    def publish(self, topic: str, msg) -> None:
        if topic not in self._publishers:
            qos = self.qos["episode/event:publisher"] if topic == tp.EPISODE_EVENT else self.qos.get(topic, 10)
            self._publishers[topic] = self.node.create_publisher(type(msg), topic, qos)
        self._publishers[topic].publish(msg)

    def wait_for_subscriber(self, topic: str, msg_type, timeout: float = 30.0) -> bool:
        if topic not in self._publishers:
            self._publishers[topic] = self.node.create_publisher(msg_type, topic, self.qos.get(topic, 10))
        return self.spin_until(lambda: self._publishers[topic].get_subscription_count() > 0, timeout)

    def spin_until(self, predicate, timeout: float) -> bool:
        from preflow_ros.spin import spin_until

        return spin_until(self.executor, predicate, timeout, period=0.05)

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def call_reset(self, timeout: float = 30.0):
        """Call the bridge's ~/reset (std_srvs/Trigger); returns the response."""
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, "/sim_bridge/reset")
        assert client.wait_for_service(timeout_sec=timeout), "sim_bridge ~/reset not available"
        future = client.call_async(Trigger.Request())
        assert self.spin_until(future.done, timeout), "~/reset did not answer"
        return future.result()

    def finished(self) -> bool:
        return any(e["event"] == "finished" for e in self.events)

    def ends(self) -> list[dict]:
        return [e for e in self.events if e["event"] == "end"]


class RosGraph:
    def __init__(self, workdir: Path):
        import rclpy

        self.workdir = Path(workdir)
        self.lease = DomainLease()
        self.procs: dict = {}
        self._saved = {k: os.environ.get(k) for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
                                                      "RMW_IMPLEMENTATION", "ROS_LOCALHOST_ONLY")}
        env = localhost_env(self.lease.domain_id)
        for key in self._saved:
            os.environ.pop(key, None)
            if key in env:
                os.environ[key] = env[key]
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.lease.domain_id)
        self.probe = Probe(self.context)

    def start(self, name: str, **params):
        defaults = {"policy_node": {"torch_threads": 1, "stats_period": 0.5},
                    "sim_bridge": {"diagnostics_period": 0.5}}[name]
        self.procs[name] = start_node(name, {**defaults, **params}, self.lease.domain_id, self.workdir,
                                      self.log_path(name), torch_threads=1)
        return self.procs[name]

    def start_executable(self, name: str, executable: Path, params: dict, extra_env: dict | None = None,
                         ros_args: tuple = ()):
        """Run an installed executable (as `ros2 run` would) with a params file, on this graph."""
        import subprocess

        from preflow_ros.processes import write_params

        param_file = write_params(self.workdir / f"{name}.params.yaml", params)
        env = localhost_env(self.lease.domain_id, OMP_NUM_THREADS="1", **(extra_env or {}))
        cmd = [str(executable), "--ros-args", *ros_args, "--params-file", str(param_file)]
        self.procs[name] = subprocess.Popen(cmd, env=env, stdout=open(self.log_path(name), "w"),
                                            stderr=subprocess.STDOUT, start_new_session=True)
        return self.procs[name]

    def log_path(self, name: str) -> Path:
        return self.workdir / f"{name}.log"

    def log(self, name: str) -> str:
        return self.log_path(name).read_text(errors="replace") if self.log_path(name).exists() else ""

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def stop(self, name: str) -> int:
        return stop_node(self.procs[name])

    def close(self) -> None:
        import rclpy

        for proc in self.procs.values():
            stop_node(proc)
        # Destroy the probe's node before the context: its DDS participant (and a TRANSIENT_LOCAL event
        # it published) must not outlive the test and reach the next graph that leases this domain id.
        self.probe.executor.shutdown()
        self.probe.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        for key, value in self._saved.items():
            os.environ.pop(key, None)
            if value is not None:
                os.environ[key] = value
        self.lease.close()

    def __enter__(self) -> "RosGraph":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def chunk_array(msg) -> np.ndarray:
    return np.array([p.positions for p in msg.points], dtype=np.float64)
