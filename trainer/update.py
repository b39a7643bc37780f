"""The one function with side effects in training: losses -> backward -> clip -> Adam -> target EMA."""
from __future__ import annotations

import torch

from trainer.agents.base import ActorCritic
from trainer.errors import UserError
from trainer.precision import compute_precision, fastest_kernels


class NonFiniteBatchError(UserError, ValueError):
    """A training batch held NaN or inf: the dataset or replay buffer is corrupt."""


def make_optimizer(agent: ActorCritic, fused: bool = True) -> torch.optim.Optimizer:
    """One Adam over every module, as QAM (docs/qam-reference.md §1). The fused kernel does the same arithmetic in one
    pass over all parameters instead of a loop over tensors (`preflow bench --profile` shows its cost)."""
    params = [p for group in agent.module_groups().values() for p in group]
    return torch.optim.Adam(params, lr=agent.cfg.lr, fused=fused)


def check_finite(batch: dict[str, torch.Tensor]) -> None:
    for key, value in batch.items():
        if not torch.isfinite(value).all():
            bad = (~torch.isfinite(value)).sum().item()
            raise NonFiniteBatchError(f"batch field {key!r} has {bad} non-finite values (NaN/inf); "
                                      "check the dataset file or the replay buffer")


def _clip(agent: ActorCritic) -> dict[str, torch.Tensor]:
    cfg = agent.cfg
    groups = agent.module_groups()
    if cfg.clip_per_module:
        return {f"grad/{name}_norm": torch.nn.utils.clip_grad_norm_(ps, cfg.grad_clip or float("inf"))
                for name, ps in groups.items()}
    params = [p for ps in groups.values() for p in ps]
    return {"grad/norm": torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip or float("inf"))}


def update_step(agent: ActorCritic, optimizer: torch.optim.Optimizer, batch: dict[str, torch.Tensor],
                validate: bool = True, batched_samples: bool = True) -> dict[str, torch.Tensor]:
    """One gradient step. Returns detached metric tensors (convert with float() only when logging)."""
    if validate:
        check_finite(batch)
    device = batch["observations"].device
    with fastest_kernels(agent.cfg.precision, device):
        with compute_precision(agent.cfg.precision, device):  # forward only; backward follows it
            total, info = agent.losses(batch, batched_samples)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        info.update(_clip(agent))
        optimizer.step()
        agent.update_target()
    info["loss/total"] = total.detach()
    return info
