"""Helpers for tests that run the real nodes as processes on a private localhost ROS graph.

    with RosGraph(tmp_path) as g:
        g.start("sim_bridge", episodes=2)
        g.start("policy_node", checkpoint=str(ckpt))
        chunks = g.observer.collect("action_chunk", JointTrajectory)
        assert g.observer.spin_until(g.observer.finished, timeout=60)

No mocks: real rclpy over Fast DDS, real torch and MuJoCo in the node processes (torch pinned to
one thread, as the machine has two cores). Each graph leases its own ROS_DOMAIN_ID
(`preflow_ros/graph/private_graph.py`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from preflow_ros.graph.private_graph import PrivateGraph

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


class RosGraph(PrivateGraph):
    """A PrivateGraph with the tests' settings: torch on one thread in every node, diagnostics
    every 0.5 s, and an observer ("test_probe") that follows episode events and diagnostics."""

    DEFAULTS = {"policy_node": {"torch_threads": 1, "stats_period": 0.5, "diagnostics_period": 0.5},
                "sim_bridge": {"diagnostics_period": 0.5}}

    def __init__(self, workdir: Path):
        super().__init__(workdir, node_name="test_probe", spin_period=0.05)
        self.observer.follow_events()
        self.observer.follow_diagnostics()

    def start(self, name: str, **params):
        return super().start(name, {**self.DEFAULTS[name], **params}, torch_threads=1)

    def start_executable(self, name: str, executable: Path, params: dict, extra_env: dict | None = None,
                         ros_args: tuple = ()):
        """Run an installed executable (as `ros2 run` would) with a params file, on this graph."""
        return super().start(name, params, torch_threads=1, executable=executable, extra_env=extra_env,
                             ros_args=ros_args)


def chunk_array(msg) -> np.ndarray:
    return np.array([p.positions for p in msg.points], dtype=np.float64)
