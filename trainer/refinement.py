"""Proposal-conditioned refinement policies q_phi(y | s, a); the final action is a~ = a + delta * y.

Three interchangeable classes with one interface, selected by `AgentConfig.refinement`:
- `FlowRefinement`: PReFlow's conditional flow v_phi, trained with the closed-form adjoint-matching
  target (Alg. PReFlow, eq. vtgt, eq. actor-loss).
- `GaussianRefinement`: a learned diagonal Gaussian trained on the same conditional objective
  (App. abl-edit-family).
- `NoRefinement`: y = 0 (the delta = 0 ablation).

`loss(obs, proposal, grad_q_fn, q_fn, tau, delta, endpoints=None)` returns (loss, info, y1): y1 are the
endpoints the temperature update measures its dispersion on. `endpoints` are samples of this refiner
at (obs, proposal) drawn beforehand (the agent batches that rollout with the TD target's); a class whose
loss does not regress on endpoints ignores them.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from trainer.flows import reference_bridge, refinement_velocity_target
from trainer.networks import MLP, VelocityField

QFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (obs, action) -> (B,) critic mean


class FlowRefinement(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], flow_steps: int,
                 activation: str = "gelu_tanh"):
        super().__init__()
        # Zero output layer: v_phi starts at 0, so y1 = y0 ~ N(0, I) is exactly the reference.
        self.velocity = VelocityField(obs_dim + act_dim, act_dim, hidden, zero_last=True, activation=activation)
        self.flow_steps = flow_steps
        self.act_dim = act_dim

    def sample(self, obs: torch.Tensor, proposal: torch.Tensor, y0: torch.Tensor) -> torch.Tensor:
        """y1 = ODE_{v_phi}(y0; s, a) (eq. refinement-policy)."""
        return self.velocity.rollout(torch.cat([obs, proposal], dim=-1), y0, self.flow_steps)

    def loss(self, obs, proposal, grad_q_fn: QFn, q_fn: QFn, tau, delta: float, endpoints=None):
        # Endpoints from a forward rollout, held fixed (stop-gradient) during the update (Alg. PReFlow).
        if endpoints is None:
            with torch.no_grad():
                endpoints = self.sample(obs, proposal, torch.randn_like(proposal))
        y1 = endpoints.detach()
        grad_q = grad_q_fn(obs, proposal + delta * y1)  # grad_{a~} Q(s, a~_1), no graph kept
        t = torch.rand(obs.shape[0], 1, device=obs.device)
        eps = torch.randn_like(y1)
        y_t = reference_bridge(y1, t, eps)                                  # eq. reference-bridge
        v_tgt = refinement_velocity_target(y_t, t, grad_q, tau, delta)     # eq. vtgt
        cond = torch.cat([obs, proposal], dim=-1)
        v = self.velocity(cond, y_t, t)
        loss = ((v - v_tgt.detach()) ** 2).sum(-1).mean()                  # eq. actor-loss, unweighted
        return loss, {"refine/loss": loss.detach(), "refine/grad_q_norm": grad_q.norm(dim=-1).mean()}, y1


class GaussianRefinement(nn.Module):
    """q_phi(y|s,a) = N(mu(s,a), diag sigma^2(s,a)), maximising tau E[Q(s, a + delta y)] - KL(q || N(0,I))."""

    LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], flow_steps: int = 0,
                 activation: str = "gelu_tanh"):
        super().__init__()
        self.net = MLP(obs_dim + act_dim, hidden, 2 * act_dim, zero_last=True, activation=activation)  # N(0, I)
        self.act_dim = act_dim

    def _dist(self, obs, proposal):
        mean, log_std = self.net(torch.cat([obs, proposal], dim=-1)).chunk(2, dim=-1)
        return mean, log_std.clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)

    def sample(self, obs: torch.Tensor, proposal: torch.Tensor, y0: torch.Tensor) -> torch.Tensor:
        mean, log_std = self._dist(obs, proposal)
        return mean + log_std.exp() * y0  # reparameterised: y0 ~ N(0, I)

    def loss(self, obs, proposal, grad_q_fn: QFn, q_fn: QFn, tau, delta: float, endpoints=None):
        mean, log_std = self._dist(obs, proposal)
        y = mean + log_std.exp() * torch.randn_like(mean)
        q = q_fn(obs, proposal + delta * y)
        kl = 0.5 * (mean ** 2 + (2 * log_std).exp() - 1.0 - 2 * log_std).sum(-1)  # KL(N(mu, s^2) || N(0, I))
        loss = (-tau * q + kl).mean()
        return loss, {"refine/loss": loss.detach(), "refine/kl": kl.mean().detach()}, y.detach()


class NoRefinement(nn.Module):
    def __init__(self, obs_dim: int = 0, act_dim: int = 0, hidden=(), flow_steps: int = 0, activation: str = ""):
        super().__init__()

    def sample(self, obs, proposal, y0):
        return torch.zeros_like(proposal)

    def loss(self, obs, proposal, grad_q_fn, q_fn, tau, delta, endpoints=None):
        zero = torch.zeros((), device=obs.device)
        return zero, {}, torch.zeros_like(proposal)


REFINEMENT_CLASSES = {"flow": FlowRefinement, "gaussian": GaussianRefinement, "none": NoRefinement}
