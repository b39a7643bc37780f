"""Where tensors live: `--device auto|cpu|cuda|cuda:N` for every command that trains or acts.

`auto` is CUDA when torch sees a GPU, else the CPU, and a run records what it resolved to (config.yaml), as
`precision: auto` does. Asking for CUDA on a machine without it is a one-line error before anything is written.
Checkpoints are device-free (safetensors, trainer/checkpoint.py): whatever device trained them, they load on any.

Random streams stay on the CPU where reproducibility is promised: a policy's per-episode generator draws its
noise on the CPU and moves it (trainer/agents/base.py `standard_normal`), so an episode's chunks do not depend on
the device or on the batch it is decided in. Training's own draws use the device's generator (fast, seeded).

`add_device_argument` is called while a command's parser is built, for `--help` too, so this module loads torch
only inside the functions that ask it about devices (`import torch` there costs nothing once torch is loaded).
"""
from __future__ import annotations

import argparse
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

from trainer.config import TrainConfig
from trainer.errors import UserError
from trainer.field_help import add_field_argument

if TYPE_CHECKING:
    import torch

DEVICE_CHOICES = "auto|cpu|cuda|cuda:N"


class DeviceError(UserError, ValueError):
    """An unknown device name, or CUDA asked for where torch sees none."""


def resolve_device(name: str | torch.device | None = "auto") -> torch.device:
    """'auto' | 'cpu' | 'cuda' | 'cuda:N' -> a torch.device this machine has."""
    import torch

    if isinstance(name, torch.device):
        name = str(name)
    name = (name or "auto").strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    match = re.fullmatch(r"cuda(?::(\d+))?", name)
    if not match:
        raise DeviceError(f"unknown device {name!r}; choose {DEVICE_CHOICES}")
    if not torch.cuda.is_available():
        raise DeviceError(f"device {name!r} asked for, but torch sees no CUDA GPU here (torch {torch.__version__}, "
                          f"built {'with CUDA ' + torch.version.cuda if torch.version.cuda else 'for the CPU only'}); "
                          "use --device cpu, or install a CUDA build of torch (README)")
    index = int(match.group(1) or 0)
    if index >= torch.cuda.device_count():
        raise DeviceError(f"device {name!r} asked for, but torch sees {torch.cuda.device_count()} CUDA GPU(s)")
    return torch.device("cuda", index)


def device_name(device: torch.device) -> str:
    """What a run records: 'cpu' or 'cuda:N'."""
    return "cpu" if device.type == "cpu" else f"cuda:{device.index or 0}"


def add_device_argument(p: argparse.ArgumentParser, default: str | None = "auto", batch: bool = False) -> None:
    """`--device`, and with `batch` the evaluation batch `--batch` (episodes side by side, trainer/evaluation.py);
    their help is the run config's `device` and `eval_batch` fields'."""
    add_field_argument(p, TrainConfig, "device", metavar=DEVICE_CHOICES, default=default,
                       unset="default: the config's, auto unless set" if default is None else f"default {default}")
    if batch:
        add_field_argument(p, TrainConfig, "eval_batch", "--batch", metavar="B", default=1, unset="default 1")


def is_cuda(device: str | torch.device) -> bool:
    import torch

    return torch.device(device).type == "cuda"


def synchronize(device: str | torch.device) -> None:
    """Wait for the device's queued work (timings); nothing to wait for on the CPU."""
    import torch

    if is_cuda(device):
        torch.cuda.synchronize(device)


@dataclass(frozen=True)
class Compute:
    """Where an evaluating command runs: the device its decisions run on, and how many episodes it steps side
    by side with one batched decision per tick (trainer/evaluation.py)."""

    device: str = "cpu"
    batch: int = 1

    def __post_init__(self):
        if self.batch < 1:
            raise DeviceError(f"--batch must be at least 1, got {self.batch}")

    @classmethod
    def from_args(cls, args) -> "Compute":
        """From `add_device_argument(p, batch=...)`'s arguments; `auto` resolved to what this machine has."""
        return cls(device_name(resolve_device(args.device)), getattr(args, "batch", 1))


CPU = Compute()
