"""The deployable policy: numpy observation in, (h, A) action chunk plus its trace out.

This is the single implementation of action generation used by `preflow eval`, the ROS policy
node and replay; nothing else re-implements it. Randomness comes from a per-episode seeded
generator, so the same checkpoint + seed reproduces the same chunks anywhere.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from trainer.checkpoint import SHIPPED_POLICIES, load_checkpoint
from trainer.device import resolve_device
from trainer.errors import ConfigError
from trainer.flows import CommittedPrefix
from trainer.precision import compute_precision, fastest_kernels, resolve_precision

EMBEDDED_POLICY = next(iter(SHIPPED_POLICIES.values()))  # cube-single task1


@dataclass
class Decision:
    chunk: np.ndarray        # (h, A) actions to execute in order
    proposals: np.ndarray    # (K, h, A)
    q_values: np.ndarray     # (K,)
    selected: int
    refinement: np.ndarray   # (h, A) delta * y1


class Policy:
    def __init__(self, agent, config: dict, device: str = "cpu", num_proposals: int | None = None,
                 selection: str | None = None, delta: float | None = None, precision: str | None = None,
                 action_noise: float | None = None):
        self.agent, self.config, self.device = agent, config, device
        # Decisions run in fp32 unless asked: at 1-8 rows bf16 casts cost more than its matmuls save on the
        # CPU (`preflow bench` latency rows, docs/bench/precision.md), whatever precision trained the weights.
        self.precision = resolve_precision(precision or "fp32", device)
        self.num_proposals = num_proposals or agent.cfg.num_proposals
        self.selection = selection or agent.cfg.selection
        if delta is not None:
            agent.set_delta(delta)
        if action_noise is not None:
            agent.set_action_noise(action_noise)
        self.horizon, self.action_dim, self.obs_dim = agent.cfg.horizon, agent.action_dim, agent.obs_dim
        # On the CPU whatever the device: an episode's noise is the same on every device (trainer/device.py).
        self.generator = torch.Generator()
        self.generator.manual_seed(0)

    def _prefix(self, committed: np.ndarray, guidance: float) -> CommittedPrefix:
        committed = np.asarray(committed, dtype=np.float32)
        if committed.ndim != 2 or committed.shape[1] != self.action_dim or len(committed) > self.horizon:
            raise ConfigError(f"committed actions have shape {committed.shape}; expected (d <= {self.horizon}, "
                             f"{self.action_dim})")
        if self.agent.method != "preflow":
            raise ConfigError(f"committed-prefix decisions are implemented for PReFlow, not {self.agent.method!r}")
        D, n = self.horizon * self.action_dim, committed.size
        actions = torch.zeros(1, D, device=self.device)
        actions[0, :n] = torch.from_numpy(committed.reshape(-1)).to(self.device)
        mask = torch.zeros(1, D, device=self.device)
        mask[0, :n] = 1.0
        return CommittedPrefix(actions, mask, float(guidance))

    @classmethod
    def load(cls, path: str | Path | None = None, device: str | torch.device = "cpu", **overrides) -> "Policy":
        """A checkpoint (or a shipped policy's name) on `device` ('auto', 'cpu', 'cuda[:N]'; trainer/device.py)."""
        device = resolve_device(device)
        agent, config = load_checkpoint(path or EMBEDDED_POLICY, device=device)
        return cls(agent, config, device=device, **overrides)

    @property
    def env(self) -> str:
        return self.config["env"]

    @property
    def delta(self) -> float:
        """The refinement scale in use, as set: the agent holds it in a float32 buffer (0.1 -> 0.10000000149)."""
        return round(float(self.agent.delta), 6)

    def reset(self, seed: int) -> None:
        """Start an episode: the action noise stream is a function of the seed alone."""
        self.generator.manual_seed(int(seed))

    def decide(self, obs: np.ndarray, committed: np.ndarray | None = None, guidance: float = 0.0) -> Decision:
        """The chunk for `obs`. `committed` (d, A): the actions that will run while this decision is computed
        (real-time execution, trainer/execution.py); the chunk then starts with them exactly and continues
        them (PReFlow only): sampled by replacement inpainting, or by RTC's guided inpainting with maximum
        weight `guidance` > 0 (which needs autograd, so that decision runs outside inference mode)."""
        committed = committed if committed is not None and len(committed) else None  # d = 0: nothing committed
        with torch.inference_mode(not (guidance > 0 and committed is not None)):
            return self._decide(obs, committed, guidance)

    def decide_batch(self, obs: np.ndarray, generators: list[torch.Generator]) -> np.ndarray:
        """Chunks (B, h, A) for B observations (B, obs_dim) in one batched decision, state i drawing its noise
        from generators[i] exactly as `decide` draws from this policy's generator (batched evaluation, so
        each episode's stream does not depend on the batch; the chunks equal `decide`'s to float rounding)."""
        obs = self._checked(obs, (len(generators), self.obs_dim))
        o = torch.from_numpy(obs).to(self.device)
        with torch.inference_mode(), fastest_kernels(self.precision, self.device), \
                compute_precision(self.precision, self.device):
            d = self.agent.act(o, self.num_proposals, self.selection, list(generators), with_q=False)
        return d.action.view(len(obs), self.horizon, self.action_dim).cpu().numpy()

    def _checked(self, obs: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape != shape:
            raise ConfigError(f"observation has shape {obs.shape}, policy expects {shape}")
        if not np.isfinite(obs).all():
            raise ConfigError("observation contains NaN or inf")
        return obs

    def _decide(self, obs: np.ndarray, committed: np.ndarray | None, guidance: float) -> Decision:
        obs = self._checked(obs, (self.obs_dim,))
        o = torch.from_numpy(obs).to(self.device).unsqueeze(0)
        prefix = None if committed is None else self._prefix(committed, guidance)
        with fastest_kernels(self.precision, self.device), compute_precision(self.precision, self.device):
            if prefix is None:
                d = self.agent.act(o, self.num_proposals, self.selection, self.generator)
            else:
                d = self.agent.act(o, self.num_proposals, self.selection, self.generator, prefix=prefix)
        h, A = self.horizon, self.action_dim
        return Decision(
            chunk=d.action[0].view(h, A).cpu().numpy(),
            proposals=d.proposals[0].view(-1, h, A).cpu().numpy(),
            q_values=d.q_values[0].cpu().numpy(),
            selected=int(d.selected[0]),
            refinement=d.refinement[0].view(h, A).cpu().numpy(),
        )
