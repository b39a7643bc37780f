"""Node parameters declared from one table per node, with descriptions, bounds and choices.

Each node lists its parameters once as `Param` rows. `declare` declares them and validates choices and
bounds. The sim bridge declares them read-only and reads them at start-up (a bad YAML value stops it
with one clear message); the lifecycle policy node keeps them writable while unconfigured and reads
them at configure (`read`), so a supervisor can fix a value and configure again. A row with
`numbers=True` is a list of numbers (a YAML list, or one number): it defaults to unset (None), as ROS
parameter files cannot hold an empty list. The YAML files under `config/` are written from these tables
(`params_file`, scripts/write_param_files.py); a test keeps the two equal.
"""
from __future__ import annotations

import json
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

from trainer.errors import UserError


class ParameterError(UserError, ValueError):
    """A parameter value outside its documented choices or bounds."""


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    choices: tuple = ()
    min: float | None = None
    max: float | None = None
    numbers: bool = False  # a list of numbers; default None (unset)
    fixed: bool = False    # read once at start-up, read-only even where the others are not
    example: tuple = ()    # a numbers row: the value its parameter file shows, commented out

    @property
    def described(self) -> str:
        """What `ros2 param describe` and the parameter file say: the description and the choices."""
        choices = ", ".join("''" if c == "" else str(c) for c in self.choices)
        return self.description + (f" (one of {choices})" if choices else "")


def _numbers(spec: Param, value: Any) -> tuple[float, ...]:
    if value is None:
        return ()
    # A list from a parameter file, or an array('d') as rclpy returns a double array set over ~/set_parameters.
    values = list(value) if isinstance(value, Sequence) and not isinstance(value, str) else [value]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise ParameterError(f"parameter {spec.name}={value!r} must be a number or a list of numbers")
    return tuple(float(v) for v in values)


def check(spec: Param, value: Any) -> Any:
    """Validate one value against its row; returns it (a `numbers` row as a tuple of floats)."""
    if spec.numbers:
        return _numbers(spec, value)
    if spec.choices and value not in spec.choices:
        raise ParameterError(f"parameter {spec.name}={value!r} must be one of {list(spec.choices)}")
    if spec.min is not None and value < spec.min:
        raise ParameterError(f"parameter {spec.name}={value!r} must be >= {spec.min}")
    if spec.max is not None and value > spec.max:
        raise ParameterError(f"parameter {spec.name}={value!r} must be <= {spec.max}")
    return value


def declare(node, table: Sequence[Param], read_only: bool = True, validate: bool = True) -> SimpleNamespace:
    """Declare every row on `node` (described; read-only unless asked) and return the values, validated
    unless `validate` is False (the lifecycle node validates at configure, where a failure is not fatal)."""
    from rcl_interfaces.msg import ParameterDescriptor

    values = {}
    for spec in table:
        descriptor = ParameterDescriptor(description=spec.described, read_only=read_only or spec.fixed,
                                         dynamic_typing=spec.numbers)
        value = node.declare_parameter(spec.name, spec.default, descriptor).value
        values[spec.name] = check(spec, value) if validate or spec.fixed else value
    return SimpleNamespace(**values)


def read(node, table: Sequence[Param]) -> SimpleNamespace:
    """The current, validated values of every row (ParameterError on the first bad one)."""
    return SimpleNamespace(**{spec.name: check(spec, node.get_parameter(spec.name).value) for spec in table})


def defaults(table: Sequence[Param]) -> dict[str, Any]:
    """The defaults a parameter file can state (unset number lists are left out: YAML lists cannot be empty)."""
    return {spec.name: spec.default for spec in table if spec.default is not None}


def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)  # double-quoted, so 'off' stays a string
    if isinstance(value, tuple):
        return "[" + ", ".join(map(_yaml_value, value)) + "]"
    return repr(value)


def params_file(node: str, module: str, table: Sequence[Param], notes: Sequence[str] = ()) -> str:
    """The text of `config/<node>.yaml`: every row's description over its default, a number-list row commented
    out with its example (a ROS parameter file cannot hold an empty list), then `notes` (comment lines).
    `python scripts/write_param_files.py` writes the files; a test keeps them equal to this."""
    lines = [f"# {node} parameters: the defaults of PARAMS in {module}, described there (generated by",
             "# scripts/write_param_files.py; edit the table, not this file).",
             f"# {node} --ros-args --params-file config/{node}.yaml", "/**:", "  ros__parameters:"]
    for spec in table:
        lines += textwrap.wrap(spec.described, width=112, initial_indent="    # ", subsequent_indent="    # ",
                               break_on_hyphens=False)
        if spec.numbers:
            lines.append(f"    # {spec.name}: {_yaml_value(spec.example)}   # unset by default")
        else:
            lines.append(f"    {spec.name}: {_yaml_value(spec.default)}")
    lines += [f"    # {line}" if line else "    #" for line in notes]
    return "\n".join(lines) + "\n"
