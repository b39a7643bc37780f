"""Each config field's description, written once on its dataclass field, and every help text made from it.

A field is declared `described(default, "what it is")` (the text lands in the field's metadata). From that one
text come `preflow train --help`'s list of every overridable field (`fields_epilog`), the explicit flags that set a
field (`add_field_argument`: `--steps`, `eval --delta`, ...) and the policy node's ROS parameter descriptions
(preflow_ros/policy_params.py, through `help_of`). A flag or parameter that overrides a field only says what its
unset value means (`unset=`); the meaning itself is the field's. Imports no torch.
"""
from __future__ import annotations

import dataclasses
import textwrap
from typing import Any

HELP = "help"
CHOICES = "choices"


def described(default: Any, help: str, choices: tuple = ()) -> Any:
    """A dataclass field with its description (and its allowed values, where it has a fixed set)."""
    return dataclasses.field(default=default, metadata={HELP: help, CHOICES: tuple(choices)})


def _field(cls, name: str) -> dataclasses.Field:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f
    raise KeyError(f"{cls.__name__} has no field {name!r}")


def help_of(cls, name: str, unset: str | None = None) -> str:
    """The field's description, and what an override's unset value means where one is given."""
    text = _field(cls, name).metadata.get(HELP, "")
    if not text:
        raise KeyError(f"{cls.__name__}.{name} has no description (declare it with described())")
    return f"{text}; {unset}" if unset else text


def choices_of(cls, name: str) -> tuple:
    return _field(cls, name).metadata.get(CHOICES, ())


def add_field_argument(parser, cls, name: str, *flags: str, unset: str | None = "default: the config's",
                       **kwargs) -> None:
    """A flag that sets field `name` of `cls`: `--the-name` unless `flags` are given, its type and choices from
    the field, default None (unset), its help the field's description with what unset means."""
    f = _field(cls, name)
    kwargs.setdefault("default", None)
    kwargs.setdefault("help", help_of(cls, name, unset).replace("%", "%%"))
    if choices_of(cls, name):
        kwargs.setdefault("choices", choices_of(cls, name))
    if isinstance(f.default, (int, float)) and not isinstance(f.default, bool):
        kwargs.setdefault("type", type(f.default))
    parser.add_argument(*(flags or (f"--{name.replace('_', '-')}",)), **kwargs)


def _default_text(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return "null" if value is None else str(value)


def own_fields(cls) -> list[dataclasses.Field]:
    """The fields `cls` declares itself, not those it inherits from a dataclass base."""
    inherited = {f.name for base in cls.__mro__[1:] if dataclasses.is_dataclass(base) for f in dataclasses.fields(base)}
    return [f for f in dataclasses.fields(cls) if f.name not in inherited]


def fields_epilog(sections: list[tuple[str, type, str]], width: int = 116) -> str:
    """The fields each (title, dataclass, flag prefix) section declares, as `--prefixNAME (default D)` over their
    description: the help of a command whose parser takes any field as an override."""
    lines = []
    for title, cls, prefix in sections:
        lines.append(f"{title}:")
        for f in own_fields(cls):
            if HELP not in f.metadata:
                continue
            choices = f.metadata.get(CHOICES)
            text = f.metadata[HELP] + (f" [{' | '.join(map(str, choices))}]" if choices else "")
            lines.append(f"  --{prefix}{f.name} (default {_default_text(f.default)})")
            lines.extend(textwrap.wrap(text, width=width, initial_indent=" " * 6, subsequent_indent=" " * 6,
                                       break_on_hyphens=False))
        lines.append("")
    return "\n".join(lines).rstrip()
