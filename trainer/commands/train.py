"""`preflow train`: offline training, then optionally online, from the task's dataset or a checkpoint.

    preflow train --env cube-single-play-singletask-task1-v0 --dataset-path data/cube-single/cube-single-play-v0.npz
    preflow train ... --agent.delta 0.2 --agent.num_proposals 8 --steps 50000   # any config field
    preflow train --config trainer/configs/embedded/cube-single-task1.yaml --online-steps 100000

The config comes from `trainer.run_config` (`train_config`, which `preflow improve` and `preflow finetune` call
too, and `add_train_arguments`, the arguments every training command shares).
"""
from __future__ import annotations

import json

from trainer.agents import METHODS
from trainer.config import TrainConfig, overrides_help
from trainer.field_help import add_field_argument
from trainer.run_config import add_train_arguments, config_from_args
from trainer.train import train

ACCEPTS_OVERRIDES = True  # `--agent.delta 0.2`, `--eval_interval 5000`: any config field
EPILOG = ("Any config field below can be set: --agent.delta 0.2 --eval_interval 5000. The defaults shown are the "
          "dataclasses'\n(trainer/config.py); the domain's YAML (trainer/configs/), then --config, apply over them.\n\n"
          + overrides_help())


def add_arguments(p) -> None:
    add_train_arguments(p)
    p.add_argument("--method", default=None, choices=list(METHODS), help="method or ablation (default preflow)")
    add_field_argument(p, TrainConfig, "online_steps",
                       unset="default: the config's; with --resume: fine-tune a finished run")
    add_field_argument(p, TrainConfig, "init_checkpoint", "--checkpoint", unset=None)

def run(args) -> dict:
    summary = train(config_from_args(args, args.overrides), resume=args.resume, progress=not args.no_progress)
    print(json.dumps(summary, indent=2))
    return summary
