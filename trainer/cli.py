"""`preflow`: the umbrella command line.

    preflow data generate --domain cube-single --episodes 100 --out data/cube-single
    preflow train --env cube-single-play-singletask-task1-v0 --dataset-path data/cube-single/cube-single-play-v0.npz
    preflow train ... --agent.delta 0.2 --agent.num_proposals 8 --steps 50000   # any config field
    preflow eval                     # the embedded default policy on its own task, 100 episodes (test seeds 0+)
    preflow eval --checkpoint runs/preflow/checkpoint --episodes 50 --seed 0 --json out.json
    preflow toy --method flow|gaussian|qam --steps 2000 --seed 0 --out runs/toy/flow   # App. toy-edit-family
    preflow select --run runs/cs1 --episodes 100        # checkpoint, then K and delta, on validation seeds
    preflow ablate --checkpoint cube-single-task1 --episodes 100     # K=1/delta=0, K=1, delta=0, both (paired)
    preflow toy-study --variants paper,flow-weighted --seeds 0,1,2   # why the toy flow loses modes (docs/toy.md)
    preflow diagnose --checkpoint runs/cs1 --all-snapshots   # does the critic rank proposals like their returns?

Errors the user can fix (unknown env, missing/corrupt dataset, bad checkpoint) print one clear
line and exit 2, never a traceback from inside torch.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from trainer.agents import METHODS
from trainer.config import SELECTIONS
from trainer.envs import GENERATABLE
from trainer.errors import ConfigError, UserError
from trainer.execution import STRATEGIES
from trainer.precision import PRECISIONS, resolve_precision

# Exactly the project's own errors (trainer/errors.py): anything else is a bug and keeps its traceback.
USER_ERRORS = (UserError,)


def _write_json(path: str | None, payload: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(payload, indent=2))


def _parse_overrides(extra: list[str]) -> dict[str, str]:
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


def cmd_data_generate(args) -> dict:
    from trainer.data.generate import generate_play_dataset

    train_path, val_path = generate_play_dataset(args.domain, args.episodes, args.out, seed=args.seed,
                                                 episode_steps=args.episode_steps)
    result = {"train": str(train_path), "val": str(val_path), "episodes": args.episodes, "seed": args.seed}
    print(json.dumps(result, indent=2))
    return result


if TYPE_CHECKING:
    from trainer.config import TrainConfig


def train_config(env: str | None = None, config: str | None = None, method: str | None = None,
                 checkpoint: str | None = None, precision: str | None = None,
                 overrides: dict[str, str] | None = None, **fields) -> "TrainConfig":
    """A run's config, by precedence: the domain YAML < `config` < the `checkpoint`'s agent config (a
    fine-tune starts from it, on its task) < `method` < `overrides` (`{'agent.delta': '0.2'}`) < `fields`
    given (dataset_path, out, steps, seed, ...; None = not given). A `precision` asked for here (or in
    the overrides) is a requirement: refused where this machine cannot run it."""
    from trainer.config import build_config

    asked = precision or (overrides or {}).get("agent.precision")
    overrides = {**(METHODS[method] if method else {}), **(overrides or {})}
    if checkpoint:  # fine-tune: the checkpoint's own agent config and task, under the user's overrides
        from trainer.checkpoint import read_config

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


def config_from_args(args, extra: list[str]) -> "TrainConfig":
    """`train_config` from the `train` arguments (`add_train_arguments`) and `--agent.x V` overrides."""
    return train_config(args.env, args.config, getattr(args, "method", None), args.checkpoint, args.precision,
                        _parse_overrides(extra), dataset_path=args.dataset_path, dataset_dir=args.dataset_dir,
                        out=args.out, steps=args.steps, seed=args.seed,
                        online_steps=getattr(args, "online_steps", None))


def cmd_train(args, extra: list[str]) -> dict:
    from trainer.train import train

    summary = train(config_from_args(args, extra), resume=args.resume, progress=not args.no_progress)
    print(json.dumps(summary, indent=2))
    return summary


def cmd_eval(args) -> dict:
    from trainer.checkpoint import SHIPPED_POLICIES
    from trainer.evaluation import evaluate
    from trainer.policy import Policy

    if args.list_policies:
        print("\n".join(SHIPPED_POLICIES))
        return {"policies": list(SHIPPED_POLICIES)}
    policy = Policy.load(args.checkpoint, num_proposals=args.num_proposals, delta=args.delta,
                         selection=args.selection, precision=args.precision)
    if args.inference_delay is not None or args.execution is not None:
        return _eval_delayed(policy, args)
    result = evaluate(policy, args.env or policy.env, args.episodes, args.seed, progress=not args.no_progress)
    lo, hi = result.success_ci95
    print(f"{result.env}: success {result.success_rate:.3f} (95% CI {lo:.3f}-{hi:.3f}) over {result.episodes} "
          f"episodes, mean length {result.mean_episode_length:.1f}")
    return result.as_dict()


def _eval_delayed(policy, args) -> dict:
    from trainer.execution import evaluate_delayed

    r = evaluate_delayed(policy, args.env or policy.env, args.episodes, args.seed, args.inference_delay or 0,
                         args.execution or "hold", progress=not args.no_progress)
    lo, hi = r.success_ci95
    ratio = r.mean_switch_jump / r.mean_inner_delta if r.mean_inner_delta > 0 else float("nan")
    print(f"{r.env} (inference delay {r.inference_delay} steps, {r.execution}): success {r.success_rate:.3f} "
          f"(95% CI {lo:.3f}-{hi:.3f}) over {r.episodes} episodes, mean length {r.mean_episode_length:.1f}; "
          f"jump at chunk switches {r.mean_switch_jump:.3f} vs {r.mean_inner_delta:.3f} inside chunks "
          f"({ratio:.2f}x), holding {100 * r.hold_fraction:.0f}% of steps")
    return r.as_dict()


def cmd_toy(args) -> dict:
    from trainer.studies.toy import run_toy, toy_config

    cfg = toy_config(args.method, paper=args.paper, seed=args.seed, steps=args.steps, batch_size=args.batch_size,
                     eval_samples=args.eval_samples)
    result = run_toy(cfg, args.out or f"runs/toy/{args.method}")
    print(f"toy {result['method']}: KL(q||q*) {result['final_kl']:.3f} after {result['steps']} steps; near modes "
          f"{', '.join(f'{f:.2f}' for f in result['mode_fractions'])}; {result['wall_s']:.0f} s -> {result['out']}")
    return result


def add_train_arguments(t) -> None:
    """The arguments `train` shares with the commands that train (preflow_ros's `finetune`)."""
    t.add_argument("--env", default=None, help="OGBench single-task env (default cube-single task1)")
    t.add_argument("--config", default=None, help="YAML config file (domain YAML is applied first)")
    t.add_argument("--dataset-path", default=None, help="train .npz (its -val.npz must sit beside it)")
    t.add_argument("--dataset-dir", default=None, help="directory with <dataset>.npz files")
    t.add_argument("--out", default=None, help="run directory (default runs/preflow)")
    t.add_argument("--steps", type=int, default=None, help="offline gradient steps")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--precision", default=None, choices=PRECISIONS,
                   help="compute precision of hidden layers (default: the config's, else fp32). Given here it is a "
                        "requirement: bf16 needs AMX/AVX512-BF16 or a GPU, auto picks bf16 where supported. A "
                        "config file's or checkpoint's bf16 runs in fp32 where bf16 cannot (one warning)")
    t.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint")
    t.add_argument("--no-progress", action="store_true")
    t.add_argument("--json", help="write the run summary here")


def build_parser():
    """(parser, its subcommand group): `main` adds the lazily imported commands to the group."""
    p = argparse.ArgumentParser(prog="preflow", description="PReFlow trainer and ROS 2 tools.")
    sub = p.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="datasets").add_subparsers(dest="data_command", required=True)
    g = data.add_parser("generate", help="generate an OGBench play dataset with the scripted oracles")
    g.add_argument("--domain", default="cube-single", choices=GENERATABLE)
    g.add_argument("--episodes", type=int, default=100, help="training episodes (val gets episodes//10 more)")
    g.add_argument("--out", default="data", help="output directory")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--episode-steps", type=int, default=1001)
    g.add_argument("--json", help="write the result paths here")

    t = sub.add_parser("train", help="offline training with periodic evaluation",
                       epilog="Any config field can be overridden: --agent.delta 0.2 --eval_interval 5000.")
    add_train_arguments(t)
    t.add_argument("--method", default=None, choices=list(METHODS), help="method or ablation (default preflow)")
    t.add_argument("--online-steps", type=int, default=None,
                   help="online env steps after the offline phase (with --resume: fine-tune a finished run)")
    t.add_argument("--checkpoint", default=None,
                   help="start from this checkpoint's weights and config (fine-tuning on the dataset; on "
                        "recorded episodes: preflow finetune)")

    e = sub.add_parser("eval", help="evaluate a checkpoint (default: the embedded policy)")
    e.add_argument("--checkpoint", default=None,
                   help="a shipped policy's name (see --list-policies) or a checkpoint directory "
                        "(default: the embedded policy)")
    e.add_argument("--list-policies", action="store_true", help="print the shipped policies' names, one a line")
    e.add_argument("--env", default=None, help="env (default: the checkpoint's own task)")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--num-proposals", "-K", type=int, default=None, help="override K")
    e.add_argument("--delta", type=float, default=None, help="override the refinement scale")
    e.add_argument("--selection", default=None, choices=SELECTIONS)
    e.add_argument("--precision", default=None, choices=PRECISIONS,
                   help="compute precision of decisions (default fp32, whatever trained the weights)")
    e.add_argument("--inference-delay", type=int, default=None, metavar="D",
                   help="control steps between an observation and the first tick its chunk can run "
                        "(trainer/execution.py: a virtual clock, no waiting); default: lockstep")
    e.add_argument("--execution", default=None, choices=STRATEGIES,
                   help="how chunks overlap under delay: hold (ask when done, stand still d steps), naive "
                        "(ask d steps early; the new chunk replaces the old), replace (as naive, the new chunk "
                        "inpainting the d actions that run meanwhile) or rtc (real-time chunking's guided "
                        "inpainting of them); default hold")
    e.add_argument("--no-progress", action="store_true")
    e.add_argument("--json", help="write the result here")

    y = sub.add_parser("toy", help="the three-peak bandit of App. toy-edit-family (flow / Gaussian / QAM)")
    y.add_argument("--method", default="flow", choices=["flow", "gaussian", "qam"])
    y.add_argument("--steps", type=int, default=None, help="gradient steps (default 2000; --paper: 100000)")
    y.add_argument("--seed", type=int, default=0)
    y.add_argument("--out", default=None, help="output directory (default runs/toy/<method>)")
    y.add_argument("--batch-size", type=int, default=None, help="default per method; --paper: 4096 / 32768 / 4096")
    y.add_argument("--eval-samples", type=int, default=None, help="final KL samples, saved (default 10000)")
    y.add_argument("--paper", action="store_true", help="the paper's budget: 100K steps, its batch sizes, "
                                                        "100K KL samples (1-4 days per method on one CPU core)")
    y.add_argument("--json", help="write the summary here")
    return p, sub


class LazyCommand:
    """Stands in for a command module (HELP, add_arguments, run); imported only when used."""

    def __init__(self, module: str):
        self._name, self._module = module, None

    def load(self):
        if self._module is None:
            self._module = importlib.import_module(self._name)
        return self._module

    def __getattr__(self, attr):
        return getattr(self.load(), attr)


TRAINER_COMMANDS = {name: LazyCommand(f"trainer.studies.{module}") for name, module in (
    ("report", "report"), ("sweep", "sweep"), ("bench", "bench"), ("toy-study", "toy_study"),
    ("diagnose", "diagnose"), ("ablate", "ablate"), ("select", "select"))}


def main(argv: list[str] | None = None, extra_commands: dict | None = None) -> int:
    """Run `preflow`. `extra_commands` maps name -> module with `HELP`, `add_arguments(p)`, `run(args) -> dict`
    (how preflow_ros adds demo/replay without the trainer importing ROS)."""
    extra_commands = {**TRAINER_COMMANDS, **(extra_commands or {})}
    parser, sub = build_parser()
    for name, module in extra_commands.items():
        module.add_arguments(sub.add_parser(name, help=module.HELP.replace("%", "%%"),
                                            description=module.load().__doc__,
                                            formatter_class=argparse.RawDescriptionHelpFormatter))
    args, extra = parser.parse_known_args(argv)
    takes_overrides = args.command == "train" or getattr(extra_commands.get(args.command), "ACCEPTS_OVERRIDES", False)
    if extra and not takes_overrides:
        parser.error(f"unrecognised arguments: {' '.join(extra)}")
    args.overrides = extra  # `--agent.x V` for the commands that train
    try:
        if args.command == "data":
            result = cmd_data_generate(args)
        elif args.command == "train":
            result = cmd_train(args, extra)
        elif args.command == "eval":
            result = cmd_eval(args)
        elif args.command == "toy":
            result = cmd_toy(args)
        else:
            result = extra_commands[args.command].run(args)
        _write_json(getattr(args, "json", None), result or {})
    except USER_ERRORS as e:
        print(f"preflow {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
