"""How a command runs, whichever table names it: the shape every `preflow` command and benchmark has, the
arguments every one of them gets, and the one way its result and its errors come out.

A command is a module with `add_arguments(parser)` and `run(args) -> dict` (`run` turns the arguments into a call
of a typed function); its docstring is its `--help` description and an optional `EPILOG` follows it. Its one-line
summary is not in the module: the command tables (`trainer/cli.py`, `preflow_ros/cli.py`) write it beside the
module's path, so `preflow --help` lists every command without importing one. A benchmark run as
`python -m MODULE` gets the same parser and handling from `main = standalone(MODULE)`.

This module knows no command table, so a command may import it without a loop through the table.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from trainer.errors import UserError

# Exactly the project's own errors (trainer/errors.py): anything else is a bug and keeps its traceback.
USER_ERRORS = (UserError,)


@dataclass(frozen=True)
class Command:
    """One entry of a command table: where the command lives, and its line in `preflow --help`."""

    module: str
    help: str

    def load(self):
        return importlib.import_module(self.module)


def add_command_arguments(parser: argparse.ArgumentParser, module) -> None:
    """A command's own arguments, its description, and what every command has: `--json PATH`, written here
    (`run_command`) from what `run` returns."""
    parser.description, parser.epilog = module.__doc__, getattr(module, "EPILOG", None)
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    module.add_arguments(parser)
    parser.add_argument("--json", metavar="PATH", help="write the result (what the command reports) here as JSON")


def write_json(path: str | None, payload: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(payload, indent=2))


def run_command(prog: str, module, args) -> int:
    """Run a parsed command: its result to `--json`, a user error as one line and exit code 2."""
    try:
        write_json(getattr(args, "json", None), module.run(args) or {})
    except USER_ERRORS as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


def standalone(module_name: str):
    """`main(argv)` for a command module run as `python -m MODULE` (the benchmarks): the same parser and run."""
    def main(argv: list[str] | None = None) -> int:
        module = importlib.import_module(module_name)
        parser = argparse.ArgumentParser(prog=f"python -m {module_name}")
        add_command_arguments(parser, module)
        return run_command(parser.prog, module, parser.parse_args(argv))
    return main
