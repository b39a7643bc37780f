"""PReFlow: behavior flow proposals, critic selection, proposal-conditioned refinement.

Read next to the paper: `act` is Algorithm preflow-action, `refinement_loss` is Algorithm PReFlow,
`losses` is Algorithm preflow-full. Losses are pure functions of a batch; `trainer.update.update_step`
owns the optimizer, clipping and target updates.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.func import functional_call

from trainer.config import AgentConfig
from trainer.flows import euler_rollout, flow_matching_loss
from trainer.networks import CriticEnsemble, VelocityField
from trainer.refinement import REFINEMENT_CLASSES


@dataclass
class ChunkDecision:
    """One decision for a batch of states. Shapes: B states, K proposals, D = h * action_dim."""

    action: torch.Tensor      # (B, D) final a~ = clip(a + delta * y1)
    proposals: torch.Tensor   # (B, K, D) behavior proposals a_1..K
    q_values: torch.Tensor    # (B, K) critic-mean Q(s, a_i); NaN when not computed (K = 1 in training)
    selected: torch.Tensor    # (B,) index of the chosen proposal
    refinement: torch.Tensor  # (B, D) delta * y1, the applied refinement before clipping


def pessimistic_value(q: torch.Tensor, rho: float) -> torch.Tensor:
    """Q_bar = mean - rho * std over the ensemble axis 0; population std like jnp.std (App. training-procedure)."""
    return q.mean(0) - rho * q.std(0, unbiased=False)


def expectile_loss(error: torch.Tensor, kappa: float) -> torch.Tensor:
    """l_kappa(e) = |kappa - 1{e < 0}| e^2, e = target - prediction (RQL)."""
    return (kappa - (error < 0).float()).abs() * error ** 2


class PReFlowAgent(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, cfg: AgentConfig,
                 action_low: float = -1.0, action_high: float = 1.0):
        super().__init__()
        self.cfg = cfg
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.chunk_dim = action_dim * cfg.horizon
        self.action_low, self.action_high = action_low, action_high
        D = self.chunk_dim
        self.behavior = VelocityField(obs_dim, D, cfg.hidden)
        self.critic = CriticEnsemble(cfg.num_critics, obs_dim, D, cfg.hidden)
        self.target_critic = CriticEnsemble(cfg.num_critics, obs_dim, D, cfg.hidden)
        self.target_critic.load_state_dict(self.critic.state_dict())
        self.target_critic.requires_grad_(False)
        self.refiner = REFINEMENT_CLASSES[cfg.refinement](obs_dim, D, cfg.hidden, cfg.flow_steps)
        self.log_tau = nn.Parameter(torch.tensor(float(cfg.tau)).log(), requires_grad=cfg.auto_tau)
        # delta at action time; `set_delta` changes it (online override, ROS parameter) without retraining.
        self.register_buffer("delta", torch.tensor(0.0 if cfg.refinement == "none" else float(cfg.delta)))

    @property
    def tau(self) -> torch.Tensor:
        return self.log_tau.exp()

    def set_delta(self, delta: float) -> None:
        self.delta.fill_(0.0 if self.cfg.refinement == "none" else float(delta))

    def module_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by module, for per-module clipping and logging."""
        groups = {"critic": list(self.critic.parameters()), "behavior": list(self.behavior.parameters()),
                  "refiner": list(self.refiner.parameters())}
        if self.cfg.auto_tau:
            groups["tau"] = [self.log_tau]
        return groups

    # ---- action generation (Algorithm preflow-action) ----
    def clip(self, a: torch.Tensor) -> torch.Tensor:
        return a.clamp(self.action_low, self.action_high)

    def propose(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """a = ODE_{f_beta}(eps; s) for a flat batch (eq. fm-ode), clipped like QAM's flow actions."""
        return self.clip(euler_rollout(lambda x, t: self.behavior(obs, x, t), noise, self.cfg.flow_steps))

    def q_mean(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.critic(obs, actions).mean(0)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, num_proposals: int | None = None, selection: str | None = None,
            generator: torch.Generator | None = None, with_q: bool = True) -> ChunkDecision:
        K = num_proposals or self.cfg.num_proposals
        selection = selection or self.cfg.selection
        B, D = obs.shape[0], self.chunk_dim
        noise = torch.randn(B * K, D, generator=generator, device=obs.device)
        y0 = torch.randn(B, D, generator=generator, device=obs.device)
        obs_k = obs.repeat_interleave(K, dim=0)
        proposals = self.propose(obs_k, noise)                              # one batched rollout for all K
        if K > 1 or with_q:
            q = self.q_mean(obs_k, proposals).view(B, K)                     # ensemble evaluated once for all K
        else:
            q = torch.full((B, K), float("nan"), device=obs.device)
        selected = self._select(q, selection, generator) if K > 1 else torch.zeros(B, dtype=torch.long,
                                                                                      device=obs.device)
        proposals = proposals.view(B, K, D)
        a = proposals[torch.arange(B, device=obs.device), selected]
        y1 = self.refiner.sample(obs, a, y0)                                 # eq. refinement-policy
        refinement = self.delta * y1
        return ChunkDecision(self.clip(a + refinement), proposals, q, selected, refinement)

    def _select(self, q: torch.Tensor, selection: str, generator) -> torch.Tensor:
        if selection == "argmax":
            return q.argmax(dim=1)
        if selection == "softmax":  # w_i ∝ exp(tau Q(s, a_i)) (Sec. lift, practical selection)
            probs = torch.softmax(self.tau * q, dim=1)
        else:
            probs = torch.ones_like(q)
        return torch.multinomial(probs, 1, generator=generator).squeeze(1)

    # ---- losses (Algorithm preflow-full) ----
    def critic_loss(self, batch: dict[str, torch.Tensor]):
        cfg = self.cfg
        with torch.no_grad():
            next_action = self.act(batch["next_observations"], num_proposals=1, with_q=False).action
            next_q = pessimistic_value(self.target_critic(batch["next_observations"], next_action), cfg.rho)
            target = batch["rewards"] + cfg.discount ** cfg.horizon * batch["masks"] * next_q
        q = self.critic(batch["observations"], batch["actions"])                    # (M, B)
        loss = (expectile_loss(target - q, cfg.kappa) * batch["valid"]).mean()
        return loss, {"critic/loss": loss.detach(), "critic/q_mean": q.mean().detach(),
                      "critic/q_std": q.std(0, unbiased=False).mean().detach(),
                      "critic/target_mean": target.mean()}

    def behavior_flow_loss(self, batch: dict[str, torch.Tensor]):
        x1 = batch["actions"]
        x0 = torch.randn_like(x1)
        t = torch.rand(x1.shape[0], 1, device=x1.device)
        per_sample = flow_matching_loss(lambda x, tt: self.behavior(batch["observations"], x, tt), x1, x0, t)
        loss = (per_sample * batch["valid"]).mean()                                 # eq. flow-matching
        return loss, {"behavior/loss": loss.detach()}

    def _frozen_q_mean(self, critic: nn.Module):
        """Critic mean as a function of actions only: no gradient reaches the critic's parameters."""
        params = {k: v.detach() for k, v in critic.named_parameters()}
        return lambda obs, a: functional_call(critic, params, (obs, self.clip(a))).mean(0)

    def refinement_loss(self, batch: dict[str, torch.Tensor]):
        obs = batch["observations"]
        with torch.no_grad():  # training proposals come straight from pi_beta, K = 1 (Alg. PReFlow)
            proposal = self.propose(obs, torch.randn(obs.shape[0], self.chunk_dim, device=obs.device))
        target_q = self._frozen_q_mean(self.target_critic)

        def grad_q_fn(o, a_tilde):
            a_tilde = a_tilde.detach().requires_grad_(True)
            with torch.enable_grad():
                (g,) = torch.autograd.grad(target_q(o, a_tilde).sum(), a_tilde)
            return g

        tau = self.tau.detach()
        loss, info, y1 = self.refiner.loss(obs, proposal, grad_q_fn, self._frozen_q_mean(self.critic),
                                           tau, float(self.delta))
        dispersion = (y1 ** 2).mean()  # E||y1||^2 / d_act (App. autotau)
        info["refine/dispersion"] = dispersion
        info["refine/tau"] = tau
        return loss, info, dispersion

    def temperature_loss(self, dispersion: torch.Tensor) -> torch.Tensor:
        """L_tau = log tau * (sg[disp] - c) (App. autotau)."""
        return self.log_tau * (dispersion.detach() - self.cfg.dispersion_target)

    def losses(self, batch: dict[str, torch.Tensor]):
        critic_loss, info = self.critic_loss(batch)
        bc_loss, bc_info = self.behavior_flow_loss(batch)
        refine_loss, refine_info, dispersion = self.refinement_loss(batch)
        total = critic_loss + bc_loss + refine_loss
        if self.cfg.auto_tau:
            total = total + self.temperature_loss(dispersion)
        return total, {**info, **bc_info, **refine_info}

    @torch.no_grad()
    def update_target(self) -> None:
        lam = self.cfg.target_ema
        for p, tp in zip(self.critic.parameters(), self.target_critic.parameters()):
            tp.lerp_(p, lam)
