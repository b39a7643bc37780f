"""PReFlow: behavior flow proposals, critic selection, proposal-conditioned refinement.

Read next to the paper: `act` is Algorithm preflow-action, `actor_loss` is Algorithm PReFlow plus the
temperature update (App. autotau); the critic and behavior-flow losses are shared (`base.py`) and
together make Algorithm preflow-full. `trainer.update.update_step` owns optimizer and targets. Its knobs
(`PReFlowKnobs`: refinement, delta, tau, auto_tau, dispersion_target) are in `knobs.py`.
"""
from __future__ import annotations

import torch
from torch import nn

from trainer.agents.base import ActorCritic, ChunkDecision, standard_normal
from trainer.errors import ConfigError
from trainer.flows import CommittedPrefix
from trainer.refinement import REFINEMENT_CLASSES


class PReFlowAgent(ActorCritic):
    method = "preflow"

    def __init__(self, obs_dim: int, action_dim: int, cfg,
                 action_low: float = -1.0, action_high: float = 1.0):
        super().__init__(obs_dim, action_dim, cfg, action_low, action_high)
        self.refiner = REFINEMENT_CLASSES[cfg.refinement](obs_dim, self.chunk_dim, cfg.hidden, cfg.flow_steps,
                                                          activation=cfg.activation)
        self.log_tau = nn.Parameter(torch.tensor(float(cfg.tau)).log(), requires_grad=cfg.auto_tau)
        # delta at action and TD-target time; `set_delta` changes it (delta_online, ROS parameter).
        self.register_buffer("delta", torch.tensor(0.0 if cfg.refinement == "none" else float(cfg.delta)))
        # y0's scale when acting and in the TD target (1: y0 ~ N(0, I) as in the paper); not saved, like delta
        # it is the config's unless a policy sets it (`set_action_noise`, preflow eval --action-noise).
        self.action_noise = float(cfg.action_noise)

    @property
    def tau(self) -> torch.Tensor:
        return self.log_tau.exp()

    def set_delta(self, delta: float) -> None:
        self.delta.fill_(0.0 if self.cfg.refinement == "none" else float(delta))

    def set_action_noise(self, scale: float) -> None:
        if scale < 0:
            raise ConfigError(f"the action noise scale must be >= 0, got {scale}")
        self.action_noise = float(scale)

    def summary(self) -> dict:
        return {"delta": float(self.delta), "tau": float(self.tau.detach()), "refinement": self.cfg.refinement}

    def actor_modules(self) -> dict[str, list[nn.Parameter]]:
        groups = {"refiner": list(self.refiner.parameters())}
        if self.cfg.auto_tau:
            groups["tau"] = [self.log_tau]
        return groups

    # ---- action generation (Algorithm preflow-action) ----
    @torch.no_grad()
    def act(self, obs: torch.Tensor, num_proposals: int | None = None, selection: str | None = None,
            generator: torch.Generator | None = None, with_q: bool = True,
            prefix: CommittedPrefix | None = None) -> ChunkDecision:
        """With a committed `prefix` (real-time execution) the proposals inpaint it, the critic ranks them with
        it in place, and the refinement leaves it as committed."""
        proposals, q, selected, a = self.choose(self.propose, obs, num_proposals, selection, generator, with_q,
                                                self.tau, prefix)
        y0 = self.action_noise * standard_normal(a.shape[0], a.shape[1:], generator, obs.device)
        refinement = self.delta * self.refiner.sample(obs, a, y0)   # delta * y1, eq. refinement-policy
        if prefix is not None:
            refinement = prefix.keep(refinement, torch.zeros_like(refinement))
        return ChunkDecision(self.clip(a + refinement), proposals, q, selected, refinement)

    # ---- refinement update (Algorithm PReFlow) ----
    @torch.no_grad()
    def update_samples(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The TD target's K = 1 action at s' (Alg. preflow-full) and the refinement update's proposal and
        endpoint at s (Alg. PReFlow) are independent draws of the same two flows, so both states go
        through one rollout of pi_beta and one of v_phi at twice the batch: half the kernel launches,
        the same arithmetic as two `act` calls (tested)."""
        s_next, s = batch["next_observations"], batch["observations"]
        B, D = s.shape[0], self.chunk_dim
        states = torch.cat([s_next, s])
        proposals = self.propose(states, torch.randn(2 * B, D, device=s.device))
        y0 = torch.randn(2 * B, D, device=s.device)
        if self.action_noise != 1.0:  # the TD target's action is the acting policy's; the endpoints stay q_phi's
            y0[:B] *= self.action_noise
        y1 = self.refiner.sample(states, proposals, y0)
        next_actions = self.clip(proposals[:B] + self.delta * y1[:B])   # eq. refinement-policy at s'
        return {"next_actions": next_actions, "proposals": proposals[B:], "endpoints": y1[B:]}

    def refinement_loss(self, batch: dict[str, torch.Tensor], samples: dict[str, torch.Tensor] | None = None):
        obs = batch["observations"]
        if samples is None:  # training proposals come straight from pi_beta, K = 1
            with torch.no_grad():
                proposal = self.propose(obs, torch.randn(obs.shape[0], self.chunk_dim, device=obs.device))
            endpoints = None
        else:
            proposal, endpoints = samples["proposals"], samples["endpoints"]
        tau = self.tau.detach()
        loss, info, y1 = self.refiner.loss(obs, proposal, self.target_q_gradient, self.frozen_q_mean(self.critic),
                                           tau, self.delta, endpoints=endpoints)
        dispersion = (y1 ** 2).mean()  # disp = E||y1||^2 / d_act (App. autotau)
        return loss, {**info, "refine/dispersion": dispersion, "refine/tau": tau}, dispersion

    def temperature_loss(self, dispersion: torch.Tensor) -> torch.Tensor:
        """L_tau = log tau * (sg[disp] - c) (App. autotau)."""
        return self.log_tau * (dispersion.detach() - self.cfg.dispersion_target)

    def actor_loss(self, batch: dict[str, torch.Tensor], samples: dict[str, torch.Tensor] | None = None):
        loss, info, dispersion = self.refinement_loss(batch, samples)
        if self.cfg.auto_tau:
            loss = loss + self.temperature_loss(dispersion)
        return loss, info
