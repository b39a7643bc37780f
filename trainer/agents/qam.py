"""QAM (Q-learning with adjoint matching) and its Gaussian-editor variant QAM-E. Same critic, behavior flow
and data pipeline as PReFlow (`base.py`); the editor's decision rule is shared with FEdit (`editor.py`).

QAM fine-tunes a separate fast flow f_theta against the EMA behavior flow as reference: memoryless
SDE rollout (eq. memoryless-sde), the lean adjoint solved backward with vector-Jacobian products
through the reference drift (eq. lean-adjoint), and the AM regression (eq. adjoint matching).
Discretisation exactly as QAM's code (docs/qam-reference.md §7). Its knob (`QAMKnobs`) is in `knobs.py`.
"""
from __future__ import annotations

import copy

import torch

from trainer.agents.base import ActorCritic, ChunkDecision
from trainer.agents.editor import editor_decision
from trainer.gaussian_editor import GaussianEditor
from trainer.networks import VelocityField


def memoryless_sigma(t: torch.Tensor, h: float) -> torch.Tensor:
    """sigma_t = sqrt(2 (1 - t) / t), offset by one step h as in QAM's code."""
    return torch.sqrt(2 * (1 - t + h) / (t + h))


def qam_adjoint_targets(fast, base, x0: torch.Tensor, steps: int, terminal_grad_fn, inv_temp: float):
    """Roll out the memoryless SDE with the fast flow and solve the lean adjoint backward.

    fast, base: velocity functions (x, t) -> v. Returns xs (T, B, D) states x_0..x_{T-1}, ts (T,) times,
    adjs (T, B, D) lean adjoints lambda_0..lambda_{T-1}; all without autograd history.
    """
    h = 1.0 / steps
    xs, x = [], x0
    with torch.no_grad():
        for i in range(steps):
            t = torch.full((1, 1), i * h, dtype=x0.dtype, device=x0.device)
            xs.append(x)
            if i < steps - 1:
                x = x + h * (2 * fast(x, t) - x / (t + h)) + h ** 0.5 * memoryless_sigma(t, h) * torch.randn_like(x)
            else:  # the last step is the deterministic ODE with the reference flow
                x = x + h * base(x, t)
    adj = -inv_temp * terminal_grad_fn(x)                 # lambda(1) = -tau grad Q(s, X_1) (eq. lean-adjoint)
    adjs = [None] * steps
    for i in reversed(range(steps)):                      # backward solve: one VJP per step
        t = torch.full((1, 1), i * h, dtype=x0.dtype, device=x0.device)
        xi = xs[i].detach().requires_grad_(True)
        with torch.enable_grad():
            drift = 2 * base(xi, t + h) - xi / (t + h)
            (vjp,) = torch.autograd.grad(drift, xi, grad_outputs=adj)
        adj = (adj + h * vjp).detach()
        adjs[i] = adj
    ts = torch.arange(steps, dtype=x0.dtype, device=x0.device) * h
    return torch.stack(xs), ts, torch.stack(adjs)


class QAMAgent(ActorCritic):
    """QAM; with edit_scale > 0 it is QAM-E (the editor acts on the fast flow's sample)."""

    method = "qam"

    def __init__(self, obs_dim: int, action_dim: int, cfg,
                 action_low: float = -1.0, action_high: float = 1.0):
        super().__init__(obs_dim, action_dim, cfg, action_low, action_high)
        # randomly initialised, as QAM
        self.fast = VelocityField(obs_dim, self.chunk_dim, cfg.hidden, activation=cfg.activation)
        self.target_behavior = copy.deepcopy(self.behavior).requires_grad_(False)  # the AM reference
        self.editor = (GaussianEditor(obs_dim, self.chunk_dim, cfg.hidden, cfg.activation)
                       if cfg.edit_scale > 0 else None)

    def actor_modules(self):
        groups = {"fast": list(self.fast.parameters())}
        if self.editor is not None:
            groups["editor"] = list(self.editor.parameters())
        return groups

    def target_pairs(self):
        return [(self.critic, self.target_critic), (self.behavior, self.target_behavior)]

    def summary(self) -> dict:
        return {"inv_temp": self.cfg.qam_inv_temp, "edit_scale": self.cfg.edit_scale}

    def base_sample(self, obs, noise):
        return self.clip(self.fast.rollout(obs, noise, self.cfg.flow_steps))

    @torch.no_grad()
    def act(self, obs, num_proposals=None, selection=None, generator=None, with_q=True) -> ChunkDecision:
        return editor_decision(self, self.base_sample, obs, num_proposals, selection, generator, with_q,
                               self.cfg.edit_scale)

    def actor_loss(self, batch, samples=None):
        obs = batch["observations"]
        B, D, T = obs.shape[0], self.chunk_dim, self.cfg.flow_steps
        base = lambda x, t: self.target_behavior(obs, x, t)  # noqa: E731
        xs, ts, adjs = qam_adjoint_targets(lambda x, t: self.fast(obs, x, t), base,
                                           torch.randn(B, D, device=obs.device), T,
                                           lambda x: self.target_q_gradient(obs, x), self.cfg.qam_inv_temp)
        obs_t = obs.repeat(T, 1)
        x_flat, t_flat = xs.reshape(T * B, D), ts.repeat_interleave(B)[:, None]
        sigma = memoryless_sigma(t_flat, 1.0 / T)
        with torch.no_grad():
            v_base = self.target_behavior(obs_t, x_flat, t_flat)
        v_fast = self.fast(obs_t, x_flat, t_flat)
        residual = 2 * (v_fast - v_base) / sigma + sigma * adjs.reshape(T * B, D)   # eq. adjoint matching
        loss = (residual ** 2).sum(-1).view(T, B).sum(0).mean()
        info = {"qam/adj_loss": loss.detach(), "qam/adj_norm": adjs[0].norm(dim=-1).mean()}
        if self.editor is not None:
            with torch.no_grad():
                a_fast = self.base_sample(obs, torch.randn(B, D, device=obs.device))
            edit_loss, edit_info = self.editor.loss(obs, a_fast, self.frozen_q_mean(self.critic),
                                                    self.cfg.edit_scale, self.clip)
            loss, info = loss + edit_loss, {**info, **edit_info}
        return loss, info
