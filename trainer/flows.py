"""Flow math shared by every method: Euler rollouts, flow matching, the Gaussian reference.

Equation labels refer to the PReFlow paper (Proposal-Conditioned Refinement Flows).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

Velocity = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (x, t) -> dx/dt


@dataclass(frozen=True)
class CommittedPrefix:
    """The start of a chunk that is already committed when it is computed (real-time execution,
    trainer/execution.py): the actions that run while the policy thinks. `actions` (B, D) holds them at
    their flat chunk positions, `mask` (B or 1, D) is 1 there and 0 elsewhere."""

    actions: torch.Tensor
    mask: torch.Tensor
    guidance: float = 0.0  # 0: replacement inpainting; > 0: RTC's guided inpainting, this maximum weight (beta)

    def repeat_interleave(self, k: int) -> "CommittedPrefix":
        """The prefix of each of B states for each of its K proposals (rows in `choose`'s order)."""
        mask = self.mask if self.mask.shape[0] == 1 else self.mask.repeat_interleave(k, dim=0)
        return CommittedPrefix(self.actions.repeat_interleave(k, dim=0), mask, self.guidance)

    def inpaint(self, x: torch.Tensor, x0: torch.Tensor, t: float) -> torch.Tensor:
        """Replacement inpainting: on committed entries x_t is put back on the straight path from its noise
        to the committed action, (1 - t) x0 + t a (the interpolant eq. flow-matching trains on), so at t = 1
        the sample holds the committed actions exactly and the free entries were generated next to them."""
        return torch.where(self.mask.bool(), (1.0 - t) * x0 + t * self.actions, x)

    def keep(self, chunk: torch.Tensor, proposal: torch.Tensor) -> torch.Tensor:
        """`chunk` with the committed entries of `proposal` (a refinement must not move committed actions)."""
        return torch.where(self.mask.bool(), proposal, chunk)


def euler_rollout(velocity: Velocity, x0: torch.Tensor, steps: int) -> torch.Tensor:
    """ODE_f(x0): integrate dx/dt = f(x, t) from t=0 to 1 with `steps` Euler steps (eq. fm-ode)."""
    x = x0
    dt = 1.0 / steps
    for i in range(steps):
        t = torch.full((1, 1), i * dt, dtype=x0.dtype, device=x0.device)
        x = x + dt * velocity(x, t)
    return x


def guidance_weight(t: float, beta: float) -> float:
    """RTC's guidance weight min(beta, d(t) / (t (1 - t))), d(t) = t^2 + (1 - t)^2; beta at the ends."""
    return beta if t <= 0.0 or t >= 1.0 else min(beta, (t * t + (1.0 - t) ** 2) / (t * (1.0 - t)))


def guided_inpainting_rollout(velocity: Velocity, x0: torch.Tensor, steps: int,
                              prefix: CommittedPrefix) -> torch.Tensor:
    """Real-time chunking's guided sampler (Black et al., 2025) in this project's time convention (t = 0 noise,
    1 data): at each Euler step the velocity is corrected towards the committed actions by the gradient of
    the weighted error of the predicted endpoint, x1_hat = x_t + (1 - t) v(x_t, t):
        v <- v + w(t) (d x1_hat / d x_t)^T [mask * (actions - x1_hat)]
    one vector-Jacobian product through the velocity network per step, batched over every row."""
    x, dt = x0, 1.0 / steps
    for i in range(steps):
        t = i / steps
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = velocity(xg, torch.full((1, 1), t, dtype=x0.dtype, device=x0.device))
            x1_hat = xg + (1.0 - t) * v
            (g,) = torch.autograd.grad(x1_hat, xg, grad_outputs=prefix.mask * (prefix.actions - x1_hat.detach()))
        x = x.detach() + dt * (v.detach() + guidance_weight(t, prefix.guidance) * g)
    return x


def flow_matching_loss(velocity: Velocity, x1: torch.Tensor, x0: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Per-sample rectified-flow loss (eq. flow-matching): ||f(x_t, t) - (x1 - x0)||^2, mean over dims."""
    x_t = (1.0 - t) * x0 + t * x1
    return ((velocity(x_t, t) - (x1 - x0)) ** 2).mean(dim=-1)


def reference_variance(t: torch.Tensor) -> torch.Tensor:
    """d(t) = t^2 + (1-t)^2: the marginal variance of the linear Gaussian reference (App. control-details)."""
    return t * t + (1.0 - t) ** 2


def reference_velocity(y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """v_0(y, t) = (2t - 1) y / d(t), the memoryless linear Gaussian reference flow (Sec. am)."""
    return (2.0 * t - 1.0) / reference_variance(t) * y


def reference_bridge(y1: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """y_t = t y_1 + (1 - t) eps, the reference process conditioned on its endpoint (eq. reference-bridge)."""
    return t * y1 + (1.0 - t) * eps


def refinement_velocity_target(y_t: torch.Tensor, t: torch.Tensor, grad_q: torch.Tensor,
                               tau: torch.Tensor | float, delta: float) -> torch.Tensor:
    """Closed-form adjoint-matching target (eq. vtgt).

    v_tgt = (2t-1)/d(t) * y_t + tau * delta * (1-t)/d(t) * grad_{a~} Q(s, a + delta y_1)
    """
    d = reference_variance(t)
    return reference_velocity(y_t, t) + tau * delta * (1.0 - t) / d * grad_q
