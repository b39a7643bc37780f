"""What every method shares (docs/qam-reference.md §1–§3): the critic ensemble and its target, the behavior flow,
the TD loss with a pessimistic target, the flow-matching BC loss, and frozen critic views for actors.

A method subclasses `ActorCritic` and provides `act` (its action generation) and `actor_loss`.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.func import functional_call

from trainer.errors import ConfigError
from trainer.flows import CommittedPrefix, flow_matching_loss
from trainer.networks import CriticEnsemble, VelocityField


@dataclass
class ChunkDecision:
    """One decision for a batch of states. Shapes: B states, K proposals, D = h * action_dim."""

    action: torch.Tensor      # (B, D) the final, clipped action chunk
    proposals: torch.Tensor   # (B, K, D) base proposals (behavior flow for PReFlow, fast flow for QAM)
    q_values: torch.Tensor    # (B, K) critic-mean Q(s, a_i); NaN when not computed
    selected: torch.Tensor    # (B,) index of the chosen proposal
    refinement: torch.Tensor  # (B, D) what the method added to the chosen proposal before clipping


def standard_normal(batch: int, per_state: tuple[int, ...], generator, device) -> torch.Tensor:
    """(batch, *per_state) N(0, I) noise on `device`. `generator`: None (the device's own stream, training),
    one torch.Generator for the whole block, or a sequence of `batch` generators, one per state, so a state
    draws what it would draw alone whatever batch it is decided in (batched evaluation). A generator's noise
    is drawn where the generator lives (a policy's is on the CPU, trainer/policy.py) and then moved, so an
    episode's noise is the same on every device."""
    if generator is None:
        return torch.randn(batch, *per_state, device=device)
    if isinstance(generator, (list, tuple)):
        if len(generator) != batch:
            raise ValueError(f"{len(generator)} generators for a batch of {batch} states")
        noise = torch.stack([torch.randn(per_state, generator=g, device=g.device) for g in generator])
    else:
        noise = torch.randn(batch, *per_state, generator=generator, device=generator.device)
    return noise.to(device)


def sample_index(probs: torch.Tensor, generator) -> torch.Tensor:
    """One index per row of `probs` (B, K), drawn with `generator` as `standard_normal` takes it."""
    if isinstance(generator, (list, tuple)):
        rows = [torch.multinomial(p[None].to(g.device), 1, generator=g) for p, g in zip(probs, generator)]
        return torch.cat(rows).squeeze(1).to(probs.device)
    on = probs if generator is None else probs.to(generator.device)
    return torch.multinomial(on, 1, generator=generator).squeeze(1).to(probs.device)


def pessimistic_value(q: torch.Tensor, rho: float) -> torch.Tensor:
    """Q_bar = mean - rho * std over the ensemble axis 0; population std like jnp.std (App. training-procedure)."""
    return q.mean(0) - rho * q.std(0, unbiased=False)


def expectile_loss(error: torch.Tensor, kappa: float) -> torch.Tensor:
    """l_kappa(e) = |kappa - 1{e < 0}| e^2, e = target - prediction (RQL)."""
    return (kappa - (error < 0).float()).abs() * error ** 2


class ActorCritic(nn.Module):
    method = "base"
    delta_bounds = "refinement"   # what `set_delta` scales, as studies name it (FEdit: "edit")

    def __init__(self, obs_dim: int, action_dim: int, cfg,
                 action_low: float = -1.0, action_high: float = 1.0):
        super().__init__()
        self.cfg = cfg
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.chunk_dim = action_dim * cfg.horizon
        self.action_low, self.action_high = action_low, action_high
        self.behavior = VelocityField(obs_dim, self.chunk_dim, cfg.hidden, activation=cfg.activation)
        self.critic = CriticEnsemble(cfg.num_critics, obs_dim, self.chunk_dim, cfg.hidden, cfg.activation)
        self.target_critic = CriticEnsemble(cfg.num_critics, obs_dim, self.chunk_dim, cfg.hidden, cfg.activation)
        self.target_critic.load_state_dict(self.critic.state_dict())
        self.target_critic.requires_grad_(False)

    # ---- interface for methods ----
    def act(self, obs, num_proposals=None, selection=None, generator=None, with_q=True) -> ChunkDecision:
        raise NotImplementedError

    def actor_loss(self, batch: dict[str, torch.Tensor],
                   samples: dict[str, torch.Tensor] | None = None) -> tuple[torch.Tensor, dict]:
        """The method's actor loss; `samples` is what `update_samples` drew for this batch (None: draw)."""
        raise NotImplementedError

    def actor_modules(self) -> dict[str, list[nn.Parameter]]:
        raise NotImplementedError

    def set_delta(self, delta: float) -> None:
        raise ConfigError(f"method {self.method!r} has no refinement scale delta to override")

    def set_action_noise(self, scale: float) -> None:
        raise ConfigError(f"method {self.method!r} has no refinement or edit noise to scale")

    def summary(self) -> dict:
        """Method-specific fields for the checkpoint's config.json."""
        return {}

    # ---- shared pieces ----
    def module_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by module, for per-module clipping and the optimizer."""
        return {"critic": list(self.critic.parameters()), "behavior": list(self.behavior.parameters()),
                **self.actor_modules()}

    def clip(self, a: torch.Tensor) -> torch.Tensor:
        return a.clamp(self.action_low, self.action_high)

    def propose(self, obs: torch.Tensor, noise: torch.Tensor, prefix: CommittedPrefix | None = None) -> torch.Tensor:
        """a = ODE_{f_beta}(eps; s) for a flat batch (eq. fm-ode), clipped like QAM's flow actions; with a
        committed prefix, sampled as its inpainting (the prefix's entries come out as committed)."""
        return self.clip(self.behavior.rollout(obs, noise, self.cfg.flow_steps, prefix))

    def q_mean(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.critic(obs, actions).mean(0)

    def frozen_q_mean(self, critic: nn.Module):
        """Critic mean as a function of actions only: no gradient reaches the critic's parameters.
        Actions are clipped, so the gradient is zero outside the bounds (QAM's clip_adj)."""
        params = {k: v.detach() for k, v in critic.named_parameters()}
        return lambda obs, a: functional_call(critic, params, (obs, self.clip(a))).mean(0)

    def q_gradient(self, critic: nn.Module, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """grad_a mean_j Q_j(s, a) of `critic`, per row; no graph kept, nothing reaches the critic's parameters."""
        actions = actions.detach().requires_grad_(True)
        with torch.enable_grad():
            (g,) = torch.autograd.grad(self.frozen_q_mean(critic)(obs, actions).sum(), actions)
        return g

    def target_q_gradient(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """grad_a mean_j Qbar_j(s, a) with the target ensemble (QAM's use_target_grad)."""
        return self.q_gradient(self.target_critic, obs, actions)

    def choose(self, base_sample, obs: torch.Tensor, num_proposals: int | None, selection: str | None,
               generator, with_q: bool, tau: float | torch.Tensor = 1.0, prefix: CommittedPrefix | None = None):
        """K base samples per state in one batched rollout, scored by the ensemble once, one chosen per state.
        With a committed prefix every proposal is sampled around it, so the critic scores each with the
        prefix in place: what will run.

        Returns proposals (B, K, D), q (B, K) (NaN if not computed), selected (B,), chosen (B, D).
        """
        K = num_proposals or self.cfg.num_proposals
        B, D = obs.shape[0], self.chunk_dim
        obs_k = obs.repeat_interleave(K, dim=0)
        noise = standard_normal(B, (K, D), generator, obs.device).view(B * K, D)
        if prefix is None:
            flat = base_sample(obs_k, noise)
        else:  # scored (and returned) with the committed actions in place, as they will run
            prefix_k = prefix.repeat_interleave(K)
            flat = prefix_k.keep(base_sample(obs_k, noise, prefix_k), prefix_k.actions)
        if K > 1 or with_q:
            q = self.q_mean(obs_k, flat).view(B, K)
        else:
            q = torch.full((B, K), float("nan"), device=obs.device)
        if K > 1:
            selected = self.select(q, selection or self.cfg.selection, generator, tau)
        else:
            selected = torch.zeros(B, dtype=torch.long, device=obs.device)
        proposals = flat.view(B, K, D)
        return proposals, q, selected, proposals[torch.arange(B, device=obs.device), selected]

    def select(self, q: torch.Tensor, selection: str, generator, tau: float | torch.Tensor = 1.0) -> torch.Tensor:
        if selection == "argmax":
            return q.argmax(dim=1)
        if selection == "softmax":  # w_i ∝ exp(tau Q(s, a_i)) (Sec. lift, practical selection)
            probs = torch.softmax(tau * q, dim=1)
        else:
            probs = torch.ones_like(q)
        return sample_index(probs, generator)

    @torch.no_grad()
    def update_samples(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Every no-graph sample an update needs, drawn before the losses: here the TD target's action at
        s'. A method whose actor also samples at s overrides this to draw both in one batched rollout."""
        return {"next_actions": self.act(batch["next_observations"], num_proposals=1, with_q=False).action}

    def critic_loss(self, batch: dict[str, torch.Tensor], next_action: torch.Tensor | None = None):
        cfg = self.cfg
        with torch.no_grad():  # TD target with the current policy's K = 1 action at s' (Alg. preflow-full)
            if next_action is None:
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

    def losses(self, batch: dict[str, torch.Tensor], batched_samples: bool = True):
        """Critic + behavior-flow + actor loss. `batched_samples=False` lets each loss draw its own samples:
        the plain computation the batched one is tested against, and `preflow bench`'s reference row."""
        samples = self.update_samples(batch) if batched_samples else {"next_actions": None}
        critic_loss, info = self.critic_loss(batch, samples["next_actions"])
        bc_loss, bc_info = self.behavior_flow_loss(batch)
        actor_loss, actor_info = self.actor_loss(batch, samples if batched_samples else None)
        return critic_loss + bc_loss + actor_loss, {**info, **bc_info, **actor_info}

    def target_pairs(self):
        """(online, target) module pairs that follow Polyak averaging."""
        return [(self.critic, self.target_critic)]

    @torch.no_grad()
    def update_target(self) -> None:
        for online, target in self.target_pairs():
            for online_param, target_param in zip(online.parameters(), target.parameters()):
                target_param.lerp_(online_param, self.cfg.target_ema)
