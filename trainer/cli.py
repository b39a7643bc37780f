"""`preflow`: the umbrella command line, one registry of commands in one shape.

    preflow data generate --domain cube-single --episodes 100 --out data/cube-single
    preflow train --env cube-single-play-singletask-task1-v0 --dataset-path data/cube-single/cube-single-play-v0.npz
    preflow train ... --agent.delta 0.2 --agent.num_proposals 8 --steps 50000   # any config field
    preflow eval                     # the embedded default policy on its own task, 100 episodes (test seeds 0+)
    preflow toy --method flow|gaussian|qam --steps 2000 --seed 0 --out runs/toy/flow   # App. toy-edit-family
    preflow select --run runs/cs1 --episodes 100        # checkpoint, then K and delta, on validation seeds
    preflow ablate --checkpoint cube-single-task1 --episodes 100     # K=1/delta=0, K=1, delta=0, both (paired)
    preflow toy-study --variants paper,flow-weighted --seeds 0,1,2   # why the toy flow loses modes (docs/toy.md)
    preflow diagnose --checkpoint runs/cs1 --all-snapshots   # does the critic rank proposals like their returns?
    preflow compare runs/cube-double --episodes 100      # methods at equal budget: offline -> online, paired
    preflow q-gain runs/cube-double                      # how hard each policy pushes on its own critic
    preflow refine-probe --checkpoint RUN/snapshots/step_0050000 --dataset-path D.npz   # is the refinement timid?
    preflow screen runs/cube-double-screen               # each method's configuration from offline validation

Every command is a module with `HELP`, `add_arguments(parser)` and `run(args) -> dict` (which calls a typed
function), imported only when used, so `preflow train` never loads rclpy; preflow_ros adds its own
(`preflow_ros/cli.py`). A benchmark run as `python -m MODULE` has the same shape and `main = standalone(...)`.
Errors the user can fix (trainer/errors.py: unknown env, missing/corrupt dataset, bad checkpoint, bad
argument) print one clear line and exit 2; anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from trainer.errors import UserError

# Exactly the project's own errors (trainer/errors.py): anything else is a bug and keeps its traceback.
USER_ERRORS = (UserError,)

TRAINER_COMMANDS = {"data": "trainer.commands.data", "train": "trainer.commands.train",
                    "eval": "trainer.commands.eval", "toy": "trainer.commands.toy",
                    "select": "trainer.studies.select", "ablate": "trainer.studies.ablate",
                    "diagnose": "trainer.studies.diagnose", "toy-study": "trainer.studies.toy_study",
                    "bench": "trainer.studies.bench", "sweep": "trainer.studies.sweep",
                    "report": "trainer.studies.report", "compare": "trainer.studies.compare",
                    "q-gain": "trainer.studies.q_gain", "refine-probe": "trainer.studies.refine_probe",
                    "screen": "trainer.studies.screen"}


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


def _write_json(path: str | None, payload: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(payload, indent=2))


def _call(prog: str, module, args) -> int:
    """Run a parsed command: its result to `--json`, a user error as one line and exit code 2."""
    try:
        _write_json(getattr(args, "json", None), module.run(args) or {})
    except USER_ERRORS as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


def main(argv: list[str] | None = None, extra_commands: dict[str, str] | None = None) -> int:
    """Run `preflow`. `extra_commands` maps name -> module path (how preflow_ros adds demo, replay, ...)."""
    commands = {name: LazyCommand(path) for name, path in {**TRAINER_COMMANDS, **(extra_commands or {})}.items()}
    parser = argparse.ArgumentParser(prog="preflow", description="PReFlow trainer and ROS 2 tools.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, module in commands.items():
        module.add_arguments(sub.add_parser(name, help=module.HELP.replace("%", "%%"),
                                            description=module.load().__doc__,
                                            epilog=getattr(module.load(), "EPILOG", None),
                                            formatter_class=argparse.RawDescriptionHelpFormatter))
    args, extra = parser.parse_known_args(argv)
    if extra and not getattr(commands[args.command].load(), "ACCEPTS_OVERRIDES", False):
        parser.error(f"unrecognised arguments: {' '.join(extra)}")
    args.overrides = extra  # `--agent.x V` for the commands that train
    return _call(f"preflow {args.command}", commands[args.command], args)


def standalone(module_name: str):
    """`main(argv)` for a command module run as `python -m MODULE` (the benchmarks): the same parser and run."""
    def main(argv: list[str] | None = None) -> int:
        module = importlib.import_module(module_name)
        parser = argparse.ArgumentParser(prog=f"python -m {module_name}", description=module.__doc__,
                                         formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(parser)
        return _call(parser.prog, module, parser.parse_args(argv))
    return main


if __name__ == "__main__":
    sys.exit(main())
