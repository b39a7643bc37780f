"""Compute precision: fp32, or bf16 matmuls on CPUs with AMX/AVX-512-BF16 (and on GPUs).

bf16 is a *compute* precision only. Weights, optimizer state and checkpoints stay fp32; every hidden
matmul runs in bf16 (`torch.autocast`, or an explicit bf16 oneDNN kernel in no-graph rollouts); every
network's output layer, the losses, TD targets and velocity targets stay fp32, because Q-values of
competing proposals differ by small amounts and a bf16 critic head would quantise the ranking that
selection depends on (`docs/bench/precision.md` measures the agreement).

    with compute_precision("bf16", device):   # around a loss computation or a decision
        ...
"""
from __future__ import annotations

import contextlib
import functools
import logging
import os

import torch
from torch.nn import functional as F

from trainer.config import PRECISIONS  # `agent.precision`'s choices, declared with the config (no torch there)
from trainer.errors import UserError

__all__ = ["PrecisionError", "bf16_supported", "compute_precision", "fastest_kernels", "gradient_cosines",
           "preferred_precision", "resolve_precision"]

# Set to 1 to behave as a CPU without bf16 kernels (tests the fallback on machines that have them).
NO_BF16_ENV = "PREFLOW_NO_BF16"


class PrecisionError(UserError, ValueError):
    """An unknown precision, or bf16 asked for on a machine that cannot run it."""


def bf16_supported(device: str | torch.device = "cpu") -> bool:
    if os.environ.get(NO_BF16_ENV, "") not in ("", "0"):
        return False
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return torch.backends.mkldnn.is_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """'fp32' | 'bf16' | 'auto' -> 'fp32' | 'bf16'. Only 'auto' falls back; a bf16 request that cannot be
    met is an error, so a run never silently trains at a precision other than the one asked for."""
    if precision not in PRECISIONS:
        raise PrecisionError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
    if precision == "auto":
        return "bf16" if bf16_supported(device) else "fp32"
    if precision == "bf16" and not bf16_supported(device):
        raise PrecisionError(f"precision 'bf16' is not supported on this {torch.device(device).type} "
                             f"(no bf16 matmul kernels); choose fp32 or auto")
    return precision


def preferred_precision(precision: str, device: str | torch.device = "cpu", source: str = "the config") -> str:
    """Like `resolve_precision`, for a precision that was *recorded* (a config file, a checkpoint) rather
    than asked for on the command line: bf16 on a machine without bf16 kernels runs in fp32, with one
    warning, so a recipe or a shipped checkpoint trained on an AMX CPU still runs on any other CPU."""
    if precision == "bf16" and not bf16_supported(device):
        logging.getLogger("preflow").warning(
            f"warning: {source} asks for bf16, which this {torch.device(device).type} cannot run "
            f"(no bf16 matmul kernels): running in fp32")
        return "fp32"
    return resolve_precision(precision, device)


def compute_precision(precision: str, device: str | torch.device = "cpu"):
    """The context that makes hidden layers run at `precision` ('fp32' or 'bf16', already resolved)."""
    if precision == "bf16":
        kind = torch.device(device).type
        # No weight-cast cache on a GPU: a CUDA graph of the update (trainer/update.py) cannot capture one.
        return torch.autocast(kind, dtype=torch.bfloat16, cache_enabled=kind != "cuda")
    return contextlib.nullcontext()


def fastest_kernels(precision: str, device: str | torch.device = "cpu"):
    """The context around a whole update (forward and backward) or decision that picks this machine's faster
    kernels for `precision`: ATen's own elementwise kernels for fp32 on AVX2 CPUs, else torch's defaults."""
    if precision == "fp32" and torch.device(device).type == "cpu" and prefer_aten_kernels():
        return aten_elementwise_kernels()
    return contextlib.nullcontext()


@functools.cache
def prefer_aten_kernels() -> bool:
    """fp32 on a CPU without AVX-512 (AVX2 only: AMD Zen, older Intel): torch routes GELU through oneDNN,
    whose per-call set-up costs more than ATen's own vectorised kernel (15.5 vs 7.0 us at 8 x 256 on an AMD
    EPYC, scripts/avx2_kernels.py), and oneDNN's fused linear+GELU is slower there than MKL's GEMM plus
    ATen's GELU (docs/bench/avx2.md). On AVX-512 / AMX CPUs oneDNN stays on: that is where it was measured
    to help. Asked once per process: the kernel path does not change while it runs."""
    return torch.backends.cpu.get_cpu_capability() in ("DEFAULT", "AVX2") and hasattr(torch._C, "_set_mkldnn_enabled")


@contextlib.contextmanager
def aten_elementwise_kernels():
    """oneDNN off inside: ATen's native kernels for GELU and friends (fp32 matmuls are MKL's either way).
    torch.backends.mkldnn.flags does the same at ~30 us per use, too slow around a 3 ms decision."""
    previous = torch._C._get_mkldnn_enabled()
    torch._C._set_mkldnn_enabled(False)
    try:
        yield
    finally:
        torch._C._set_mkldnn_enabled(previous)


def low_precision_dtype(x: torch.Tensor) -> torch.dtype | None:
    """bf16 when an autocast region asks for it on x's device, else None (run as x's own dtype)."""
    device = x.device.type
    if torch.is_autocast_enabled(device) and torch.get_autocast_dtype(device) == torch.bfloat16:
        return torch.bfloat16
    return None


def fp32_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """An output layer: at the weights' own precision (fp32), whatever autocast region it is called in."""
    with torch.autocast(x.device.type, enabled=False):
        return F.linear(x.to(weight.dtype), weight, bias)


def fp32_baddbmm(bias: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """An ensemble's output layer: at the weights' own precision (fp32)."""
    with torch.autocast(x.device.type, enabled=False):
        return torch.baddbmm(bias, x.to(weight.dtype), weight)


def gradient_cosines(agent, batch: dict, seed: int = 0) -> dict[str, float]:
    """Per-module cosine similarity between one update's gradients at fp32 and at bf16, the same noise
    drawn at both (the agent's gradients are left set)."""
    grads = {}
    for precision in ("fp32", "bf16"):
        torch.manual_seed(seed)
        agent.zero_grad(set_to_none=True)
        with compute_precision(precision, batch["observations"].device):
            total, _ = agent.losses(batch)
        total.backward()
        grads[precision] = {name: torch.cat([p.grad.flatten() for p in ps if p.grad is not None])
                            for name, ps in agent.module_groups().items() if any(p.grad is not None for p in ps)}
    return {name: float(F.cosine_similarity(g, grads["bf16"][name], dim=0)) for name, g in grads["fp32"].items()}
