"""Entry point of the `preflow` command: the trainer's subcommands plus the ROS tools.

Each ROS subcommand lives in its own module exposing `HELP`, `add_arguments(parser)` and
`run(args) -> dict`; modules are imported lazily so `preflow train` never loads rclpy.
"""
from __future__ import annotations

import importlib.util
import sys

from trainer.cli import main as trainer_main

ROS_COMMANDS = {"demo": "preflow_ros.graph.demo", "replay": "preflow_ros.replay",
                "improve": "preflow_ros.graph.improve", "finetune": "preflow_ros.bags.finetune"}


def main(argv: list[str] | None = None) -> int:
    available = {name: module for name, module in ROS_COMMANDS.items() if importlib.util.find_spec(module)}
    return trainer_main(argv, extra_commands=available)


if __name__ == "__main__":
    sys.exit(main())
