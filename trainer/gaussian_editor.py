"""The Gaussian action editor, a network with its loss: the edit QAM-E and FEdit/EXPO put on a base sample (the
FEdit agent is trainer/agents/editor.py; docs/qam-reference.md §7).

edit ~ TanhNormal(MLP(concat(s, a_base))), a = clip(a_base + edit_scale * edit), trained SAC-style:
maximise the online critic's mean with an entropy bonus whose weight alpha is tuned toward
target entropy -0.5 * D.
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from trainer.networks import MLP

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


class GaussianEditor(nn.Module):
    def __init__(self, obs_dim: int, chunk_dim: int, hidden: tuple[int, ...], activation: str = "gelu_tanh"):
        super().__init__()
        # QAM's editor MLP ends in an activation before the two heads; the heads are the last layer here.
        self.net = MLP(obs_dim + chunk_dim, hidden, 2 * chunk_dim, activation=activation)
        self.log_alpha = nn.Parameter(torch.zeros(()))  # alpha = 1 at init (QAM's LogParam)
        self.target_entropy = -0.5 * chunk_dim

    def sample(self, obs: torch.Tensor, base: torch.Tensor, noise: torch.Tensor):
        """Returns (edit in (-1, 1), log-prob with the tanh Jacobian) for reparameterised noise."""
        mean, log_std = self.net(torch.cat([obs, base], dim=-1)).chunk(2, dim=-1)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        pre_tanh = mean + log_std.exp() * noise
        log_prob = (-0.5 * noise ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1)
        return torch.tanh(pre_tanh), log_prob

    def loss(self, obs, base, q_fn, edit_scale: float, clip):
        edit, log_prob = self.sample(obs, base, torch.randn_like(base))
        q = q_fn(obs, clip(base + edit_scale * edit))
        alpha = self.log_alpha.exp()
        q_loss = -q.mean()
        entropy_loss = (alpha.detach() * log_prob).mean()
        alpha_loss = alpha * (-log_prob.mean().detach() - self.target_entropy)
        return q_loss + entropy_loss + alpha_loss, {"edit/q": q.mean().detach(), "edit/alpha": alpha.detach(),
                                                   "edit/entropy": -log_prob.mean().detach()}
