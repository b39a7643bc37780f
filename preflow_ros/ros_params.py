"""Node parameters declared from one table per node, with descriptions, bounds and choices.

Each node lists its parameters once as `Param` rows; `declare` declares them read-only (the
nodes read them at start-up; changing the checkpoint or the env mid-run is a restart) and
validates choices and bounds, so a bad YAML value stops the node with one clear message.
The YAML files under `config/` mirror these tables; a test keeps the two in sync.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, Sequence


class ParameterError(ValueError):
    """A parameter value outside its documented choices or bounds."""


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    choices: tuple = ()
    min: float | None = None
    max: float | None = None


def check(spec: Param, value: Any) -> Any:
    """Validate one value against its row; returns it unchanged."""
    if spec.choices and value not in spec.choices:
        raise ParameterError(f"parameter {spec.name}={value!r} must be one of {list(spec.choices)}")
    if spec.min is not None and value < spec.min:
        raise ParameterError(f"parameter {spec.name}={value!r} must be >= {spec.min}")
    if spec.max is not None and value > spec.max:
        raise ParameterError(f"parameter {spec.name}={value!r} must be <= {spec.max}")
    return value


def declare(node, table: Sequence[Param]) -> SimpleNamespace:
    """Declare every row on `node` (read-only, described) and return the validated values."""
    from rcl_interfaces.msg import ParameterDescriptor

    values = {}
    for spec in table:
        extra = f" (one of {', '.join(map(str, spec.choices))})" if spec.choices else ""
        descriptor = ParameterDescriptor(description=spec.description + extra, read_only=True)
        values[spec.name] = check(spec, node.declare_parameter(spec.name, spec.default, descriptor).value)
    return SimpleNamespace(**values)


def defaults(table: Sequence[Param]) -> dict[str, Any]:
    return {spec.name: spec.default for spec in table}
