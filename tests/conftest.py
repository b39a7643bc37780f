"""Shared fixtures: a tiny generated dataset and a tiny trained checkpoint (real ogbench, real torch)."""
from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "disable")  # no display here; nothing in the tests renders pixels

TINY_ENV = "cube-single-play-singletask-task1-v0"

# Test tiers (pytest.ini): modules whose tests start ROS graphs or heavy subprocesses; the rest are unit.
ROS_MODULES = {"test_ros_fuzz", "test_ros_install", "test_ros_lockstep", "test_ros_robustness", "test_ros_realtime",
               "test_ros_lifecycle", "test_ros_robot", "test_ros_replay",
               "test_replay",
               "test_shipped_policies"}
SLOW_MODULES = {"test_methods", "test_sweep_report", "test_training", "test_bench", "test_toy", "test_errors",
                "test_bag_finetune", "test_data", "test_device", "test_refine_probe"}


def pytest_collection_modifyitems(items):
    import pytest

    for item in items:
        module = item.module.__name__.rpartition(".")[2]
        if module in ROS_MODULES and not item.get_closest_marker("ros") and not item.get_closest_marker("unit"):
            item.add_marker(pytest.mark.ros)
        if module in SLOW_MODULES and not item.get_closest_marker("unit") and not item.get_closest_marker("ros"):
            item.add_marker(pytest.mark.slow)
        if not item.get_closest_marker("ros") and not item.get_closest_marker("slow"):
            item.add_marker(pytest.mark.unit)
        if item.get_closest_marker("ros") and not item.get_closest_marker("flaky"):
            # One retry for tests of real nodes over DDS on a shared 2-core machine: discovery and scheduling
            # races there are not the product's behaviour under test (each one seen was fixed where it was
            # understood; docs/reliability.md). A retry shows as R in the output and in the summary's
            # "rerun" count, and a test that fails twice fails.
            item.add_marker(pytest.mark.flaky(reruns=ROS_RERUNS, reruns_delay=1))


ROS_RERUNS = 1
TINY_AGENT = {"agent.hidden": "32,32", "agent.num_critics": "2", "agent.flow_steps": "3"}


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """3 train + 1 val episodes of 300 steps of cube-single play data."""
    from trainer.data.generate import generate_play_dataset

    train, _ = generate_play_dataset("cube-single", 3, tmp_path_factory.mktemp("data"), seed=0,
                                     episode_steps=300, progress=False)
    return train


def tiny_config(dataset, out, **overrides):
    from trainer.config import build_config

    values = {**TINY_AGENT, "dataset_path": str(dataset), "out": str(out), "steps": "30", "eval_interval": "30",
              "eval_episodes": "1", "log_interval": "10", "save_interval": "10", "threads": "1"}
    values.update({k: str(v) for k, v in overrides.items()})
    return build_config(TINY_ENV, overrides=values)


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_dataset, tmp_path_factory):
    from trainer.train import train

    out = tmp_path_factory.mktemp("run")
    train(tiny_config(tiny_dataset, out, eval_episodes=0), progress=False)
    return out / "checkpoint"
