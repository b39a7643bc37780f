"""Entry point of the `preflow` command (see trainer.cli for the subcommands)."""
from trainer.cli import main

__all__ = ["main"]
