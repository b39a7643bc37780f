"""The project's error types: what the command line reports in one line (exit code 2).

`UserError` is everything a user can fix: an unknown env or method, a missing or corrupt dataset or
checkpoint, a bad argument or parameter, a bag unfit for fine-tuning. Every command catches exactly
these (`trainer/cli.py::USER_ERRORS`); anything else is a bug and keeps its traceback. The specific
types live with what they guard (`checkpoint.CheckpointError`, `data.dataset.DatasetError`, ...) and
subclass both `UserError` and the builtin they have always been (ValueError, FileNotFoundError), so
existing `except ValueError` handlers keep working.
"""
from __future__ import annotations


class UserError(Exception):
    """An error the user can fix; its message is the whole report."""


class ConfigError(UserError, ValueError):
    """A value outside what a config field, command-line argument or option allows."""
