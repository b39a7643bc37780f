"""The one function with side effects in training: losses -> backward -> clip -> Adam -> target EMA."""
from __future__ import annotations

import torch

from trainer.agents.base import ActorCritic
from trainer.errors import UserError
from trainer.precision import compute_precision, fastest_kernels


class NonFiniteBatchError(UserError, ValueError):
    """A training batch held NaN or inf: the dataset or replay buffer is corrupt."""


def make_optimizer(agent: ActorCritic, fused: bool = True, capturable: bool = False) -> torch.optim.Optimizer:
    """One Adam over every module, as QAM (docs/qam-reference.md §1). The fused kernel does the same arithmetic in one
    pass over all parameters instead of a loop over tensors (`preflow bench --profile` shows its cost).
    `capturable` keeps Adam's step count on the GPU, which a CUDA graph of the update needs (`CapturedUpdate`)."""
    params = [p for group in agent.module_groups().values() for p in group]
    return torch.optim.Adam(params, lr=agent.cfg.lr, fused=fused, capturable=capturable)


def check_finite(batch: dict[str, torch.Tensor]) -> None:
    for key, value in batch.items():
        if not torch.isfinite(value).all():
            bad = (~torch.isfinite(value)).sum().item()
            raise _nonfinite(key, bad)


def _nonfinite(key: str, count: int) -> NonFiniteBatchError:
    return NonFiniteBatchError(f"batch field {key!r} has {count} non-finite values (NaN/inf); "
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


class EagerUpdate:
    """`update_step` on a fixed agent and optimizer: what every CPU run does, one call per batch."""

    def __init__(self, agent: ActorCritic, optimizer: torch.optim.Optimizer):
        self.agent, self.optimizer = agent, optimizer

    def __call__(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return update_step(self.agent, self.optimizer, batch)

    def check(self) -> None:
        """Nothing deferred: every batch was checked before its update."""


class CapturedUpdate:
    """`update_step` recorded once as a CUDA graph and replayed per batch: one launch instead of hundreds of
    kernel launches (the CPU's Python would otherwise pace the GPU). The batch is copied into static tensors the
    graph reads; the metrics come back as the graph's static outputs. The same arithmetic and random draws as the
    eager step (tests/test_device.py compares one of each).

    The finiteness check cannot stop the graph without a device sync per update, so it is folded in: each replay
    counts the batch's non-finite values on the device, and `check()` (called before every log row and
    checkpoint, so no checkpoint ever holds weights trained on them) raises `NonFiniteBatchError`.
    """

    WARMUP = 3  # eager steps on a side stream before capture (cuBLAS handles, Adam's lazily created state)

    def __init__(self, agent: ActorCritic, optimizer: torch.optim.Optimizer, example: dict[str, torch.Tensor]):
        self.agent, self.optimizer = agent, optimizer
        self.static = {k: v.detach().clone() for k, v in example.items()}
        self.bad = {k: torch.zeros((), dtype=torch.long, device=v.device) for k, v in self.static.items()}
        saved = self._state()
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(self.WARMUP):
                update_step(agent, optimizer, self.static, validate=False)
        torch.cuda.current_stream().wait_stream(side)
        self._restore(saved)  # warm-up updates leave no trace: the first replay is the run's next update
        self.graph = torch.cuda.CUDAGraph()
        optimizer.zero_grad(set_to_none=True)
        with torch.cuda.graph(self.graph):
            for k, v in self.static.items():
                self.bad[k] += (~torch.isfinite(v)).sum()
            self.info = update_step(agent, optimizer, self.static, validate=False)

    def _state(self) -> dict:
        return {id(t): t.detach().clone() for t in self._tensors()}

    def _tensors(self):
        yield from self.agent.parameters()
        yield from self.agent.buffers()
        for state in self.optimizer.state.values():
            yield from (v for v in state.values() if isinstance(v, torch.Tensor))

    @torch.no_grad()
    def _restore(self, saved: dict) -> None:
        """In place (the graph reads these very tensors): weights as they were; optimizer state that the
        warm-up created is zeroed, which is Adam's fresh state (moments 0, step 0)."""
        for t in self._tensors():
            if id(t) in saved:
                t.copy_(saved[id(t)])
            else:
                t.zero_()

    def __call__(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        for k, v in self.static.items():
            v.copy_(batch[k], non_blocking=True)
        self.graph.replay()
        return self.info

    def check(self) -> None:
        for key, count in self.bad.items():
            if int(count):
                raise _nonfinite(key, int(count))

