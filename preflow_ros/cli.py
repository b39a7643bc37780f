"""Entry point of the `preflow` command: the trainer's subcommands (trainer/cli.py) plus the ROS tools.

Each ROS subcommand lives in its own module exposing `add_arguments(parser)` and `run(args) -> dict`; its
one-line help is written here, beside its module, and the module is imported only when it is the command
run, so `preflow --help` imports none of them and `preflow train` never loads rclpy.
"""
from __future__ import annotations

import importlib.util
import sys

from trainer.cli import main as trainer_main
from trainer.command_runner import Command

ROS_COMMANDS = {
    "demo": Command("preflow_ros.graph.demo",
                    "run sim_bridge + policy_node over ROS 2 (lockstep episodes, bags + .rrd written)"),
    "replay": Command("preflow_ros.replay",
                      "re-check, re-publish (like ros2 bag play) or export to Rerun a recorded episode bag"),
    "improve": Command("preflow_ros.graph.improve",
                       "deploy, record episode bags, fine-tune on them, redeploy (R rounds), with success per round"),
    "finetune": Command("preflow_ros.bags.finetune",
                        "fine-tune a checkpoint on recorded episode bags (alone or with its dataset)"),
}


def main(argv: list[str] | None = None) -> int:
    available = {name: c for name, c in ROS_COMMANDS.items() if importlib.util.find_spec(c.module)}
    return trainer_main(argv, extra_commands=available)


if __name__ == "__main__":
    sys.exit(main())
