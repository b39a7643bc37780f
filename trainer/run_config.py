"""A training run's config from a function call or from the command line: `train_config` (the precedence of
every source a run's config comes from), and the arguments every command that trains shares.

`preflow train` (trainer/commands/train.py), `preflow finetune` (preflow_ros/bags/finetune.py) and `preflow improve`
(preflow_ros/graph/improve.py) all build their config here, so the rooms that hold them import the trainer, not
each other's commands.
"""
from __future__ import annotations

from trainer.agents import METHODS
from trainer.checkpoint import read_config
from trainer.config import AgentConfig, TrainConfig, build_config
from trainer.device import add_device_argument
from trainer.errors import ConfigError
from trainer.field_help import add_field_argument
from trainer.precision import resolve_precision


def train_config(env: str | None = None, config: str | None = None, method: str | None = None,
                 checkpoint: str | None = None, precision: str | None = None,
                 overrides: dict[str, str] | None = None, **fields) -> TrainConfig:
    """A run's config, by precedence: the domain YAML < `config` < the `checkpoint`'s agent config (a
    fine-tune starts from it, on its task) < `method` < `overrides` (`{'agent.delta': '0.2'}`) < `fields`
    given (dataset_path, out, steps, seed, ...; None = not given). A `precision` asked for here (or in
    the overrides) is a requirement: refused where this machine cannot run it."""
    asked = precision or (overrides or {}).get("agent.precision")
    overrides = {**(METHODS[method] if method else {}), **(overrides or {})}
    if checkpoint:  # fine-tune: the checkpoint's own agent config and task, under the user's overrides
        ckpt = read_config(checkpoint)
        overrides = {**{f"agent.{k}": v for k, v in ckpt["agent"].items()}, "init_checkpoint": checkpoint,
                     **overrides}
        env = env or ckpt["env"]
    overrides.update({k: str(v) for k, v in fields.items() if v is not None})
    if precision is not None:
        overrides["agent.precision"] = precision
    if asked:  # asked for by the user: a requirement (a config file or checkpoint only prefers it)
        resolve_precision(asked)
    return build_config(env, config, overrides)


def add_train_arguments(t) -> None:
    """The arguments `train` shares with the commands that train (preflow_ros's `finetune`)."""
    add_field_argument(t, TrainConfig, "env")
    t.add_argument("--config", default=None, help="YAML config file (the domain YAML is applied first)")
    for name in ("dataset_path", "dataset_dir", "out", "steps", "seed"):
        add_field_argument(t, TrainConfig, name)
    add_field_argument(t, AgentConfig, "precision",
                       unset="default: the config's, else fp32. Given here it is a requirement; a config file's or "
                             "checkpoint's bf16 runs in fp32 where bf16 cannot (one warning)")
    add_device_argument(t, default=None)  # None: the config's `device`, auto unless set
    t.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint (on any device)")
    t.add_argument("--no-progress", action="store_true")


def parse_overrides(extra: list[str]) -> dict[str, str]:
    """`--agent.delta 0.2`, `--agent.delta=0.2`, `--steps=10` -> {'agent.delta': '0.2', ...}."""
    out, i = {}, 0
    while i < len(extra):
        arg = extra[i]
        if not arg.startswith("--"):
            raise ConfigError(f"unexpected argument {arg!r}")
        key, eq, value = arg[2:].partition("=")
        if not eq:
            if i + 1 >= len(extra):
                raise ConfigError(f"{arg} needs a value")
            value, i = extra[i + 1], i + 1
        out[key.replace("-", "_")] = value
        i += 1
    return out


def config_from_args(args, extra: list[str]) -> TrainConfig:
    """`train_config` from the `train` arguments (`add_train_arguments`) and `--agent.x V` overrides."""
    return train_config(args.env, args.config, getattr(args, "method", None), args.checkpoint, args.precision,
                        parse_overrides(extra), dataset_path=args.dataset_path, dataset_dir=args.dataset_dir,
                        out=args.out, steps=args.steps, seed=args.seed, device=args.device,
                        online_steps=getattr(args, "online_steps", None))
