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

Every command is a module with `add_arguments(parser)` and `run(args) -> dict` (which calls a typed function;
trainer/command_runner.py), listed below with its one-line help, and imported only when it is the command run:
`preflow --help` imports none, `preflow train` never loads rclpy. preflow_ros adds its own (`preflow_ros/cli.py`).
Errors the user can fix (trainer/errors.py: unknown env, missing/corrupt dataset, bad checkpoint, bad
argument) print one clear line and exit 2; anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import sys

from trainer.command_runner import Command, add_command_arguments, run_command

TRAINER_COMMANDS = {
    "data": Command("trainer.commands.data",
                    "datasets: `data generate` makes an OGBench play dataset with the scripted oracles"),
    "train": Command("trainer.commands.train",
                     "offline training with periodic evaluation (then online with --online-steps)"),
    "eval": Command("trainer.commands.eval", "evaluate a checkpoint (default: the embedded policy)"),
    "toy": Command("trainer.commands.toy", "the three-peak bandit of App. toy-edit-family (flow / Gaussian / QAM)"),
    "select": Command("trainer.studies.select", "choose the checkpoint, then K and delta, on validation seeds"),
    "ablate": Command("trainer.studies.ablate", "ablation of selection and refinement on one checkpoint: "
                                                "K=1/delta=0, K=1/delta, K/delta=0, K/delta"),
    "diagnose": Command("trainer.studies.diagnose",
                        "does the critic rank the behavior flow's K proposals like the returns that follow them?"),
    "toy-study": Command("trainer.studies.toy_study", "the toy's mode-collapse investigation: variants of the "
                                                      "refinement-flow update, several seeds"),
    "bench": Command("trainer.studies.bench", "time training updates (PReFlow, QAM, editor) and action generation"),
    "sweep": Command("trainer.studies.sweep", "run a grid of training runs as Ray tasks (local Ray or a cluster)"),
    "report": Command("trainer.studies.report",
                      "aggregate runs into success tables with 95% CIs and learning curves"),
    "compare": Command("trainer.studies.compare",
                       "PReFlow against the baselines: offline and online ends on the same test episodes, paired"),
    "q-gain": Command("trainer.studies.q_gain",
                      "how far each policy's chunk beats its behavior flow under its own critic (no simulator)"),
    "refine-probe": Command("trainer.studies.refine_probe",
                            "probe PReFlow's refinement (or FEdit's edit) against its critic: training trace, learned "
                            "mean against the tilt's, acting variants"),
    "screen": Command("trainer.studies.screen",
                      "choose each method's configuration from offline screening runs' validation curves"),
}


def _chosen(argv: list[str]) -> str | None:
    """The command named on the line: the first word that is not an option (the top level takes no values)."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None, extra_commands: dict[str, Command] | None = None) -> int:
    """Run `preflow`. `extra_commands` adds name -> Command (how preflow_ros adds demo, replay, ...). Every
    command gets a parser with its help line; only the chosen one's module is imported and its arguments added."""
    argv = sys.argv[1:] if argv is None else list(argv)
    commands = {**TRAINER_COMMANDS, **(extra_commands or {})}
    parser = argparse.ArgumentParser(prog="preflow", description="PReFlow trainer and ROS 2 tools.")
    sub = parser.add_subparsers(dest="command", required=True)
    parsers = {name: sub.add_parser(name, help=command.help.replace("%", "%%")) for name, command in commands.items()}
    name = _chosen(argv)
    module = commands[name].load() if name in commands else None
    if module is not None:
        add_command_arguments(parsers[name], module)
    args, extra = parser.parse_known_args(argv)  # an unknown or missing command ends here, with argparse's message
    if extra and not getattr(module, "ACCEPTS_OVERRIDES", False):
        parser.error(f"unrecognised arguments: {' '.join(extra)}")
    args.overrides = extra  # `--agent.x V` for the commands that train
    return run_command(f"preflow {args.command}", module, args)


if __name__ == "__main__":
    sys.exit(main())
