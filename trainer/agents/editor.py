"""FEdit / EXPO: a Gaussian editor on top of the behavior flow's proposal, trained to raise Q within a
bounded edit (`trainer/gaussian_editor.py`). Same critic, behavior flow and data pipeline as PReFlow (`base.py`).
`editor_decision` (choose among K base samples by Q, then edit) is also QAM-E's (`qam.py`).

Knobs (`EditorKnobs`, in `knobs.py`): `edit_scale` (the edit's bound, > 0; preset 0.2), with K = `num_proposals`
base samples, and with K > 1 `editor_selection`: `edited` (the default) edits every base sample and keeps the edited
chunk with the highest Q, as QAM's FEdit does with `best_of_n`; `proposals` keeps the base sample with the highest Q
and edits that one.
At action time the bound is FEdit's delta: `set_delta` changes it as it changes PReFlow's refinement scale (0: the
behavior flow alone), so `preflow eval --delta`, `preflow ablate` and the policy node's `delta` read the same on both.
"""
from __future__ import annotations

import torch

from trainer.agents.base import ActorCritic, ChunkDecision, standard_normal
from trainer.errors import ConfigError
from trainer.gaussian_editor import GaussianEditor


class EditorAgent(ActorCritic):
    """FEdit / EXPO: the Gaussian editor on top of the BC flow's proposal."""

    method = "editor"
    delta_bounds = "edit"

    def __init__(self, obs_dim: int, action_dim: int, cfg,
                 action_low: float = -1.0, action_high: float = 1.0):
        super().__init__(obs_dim, action_dim, cfg, action_low, action_high)
        self.editor = GaussianEditor(obs_dim, self.chunk_dim, cfg.hidden, cfg.activation)
        self.delta = float(cfg.edit_scale)   # the edit's bound when acting; training's loss keeps cfg.edit_scale
        self.action_noise = float(cfg.action_noise)  # the editor's noise scale when acting (and in TD targets)

    def set_delta(self, delta: float) -> None:
        if delta < 0:
            raise ConfigError(f"the edit scale must be >= 0, got {delta}")
        self.delta = float(delta)

    def set_action_noise(self, scale: float) -> None:
        if scale < 0:
            raise ConfigError(f"the action noise scale must be >= 0, got {scale}")
        self.action_noise = float(scale)

    def actor_modules(self):
        return {"editor": list(self.editor.parameters())}

    def summary(self) -> dict:
        return {"edit_scale": self.cfg.edit_scale}

    @torch.no_grad()
    def act(self, obs, num_proposals=None, selection=None, generator=None, with_q=True) -> ChunkDecision:
        return editor_decision(self, self.propose, obs, num_proposals, selection, generator, with_q, self.delta,
                               self.action_noise)

    def actor_loss(self, batch, samples=None):
        obs = batch["observations"]
        with torch.no_grad():
            proposal = self.propose(obs, torch.randn(obs.shape[0], self.chunk_dim, device=obs.device))
        return self.editor.loss(obs, proposal, self.frozen_q_mean(self.critic), self.cfg.edit_scale, self.clip)


def editor_decision(agent: ActorCritic, base_sample, obs, num_proposals, selection, generator,
                    with_q, edit_scale: float, noise_scale: float = 1.0) -> ChunkDecision:
    """K base samples, the agent's Gaussian editor (if it has one) bounded by edit_scale, its noise scaled by
    noise_scale (0: the editor's mean, tanh(mu)), and one chunk per state chosen by Q: among the edited chunks
    (`editor_selection: edited`, QAM's best_of_n) or among the base samples before the edit (`proposals`)."""
    editor = getattr(agent, "editor", None)
    k = num_proposals or agent.cfg.num_proposals
    if editor is not None and edit_scale > 0 and k > 1 and agent.cfg.editor_selection == "edited":
        return best_of_edited(agent, editor, base_sample, obs, k, selection, generator, edit_scale, noise_scale)
    proposals, q, selected, a = agent.choose(base_sample, obs, num_proposals, selection, generator, with_q)
    if editor is None or edit_scale == 0:
        refinement = torch.zeros_like(a)
    else:
        noise = noise_scale * standard_normal(a.shape[0], a.shape[1:], generator, obs.device)
        refinement = edit_scale * editor.sample(obs, a, noise)[0]
    return ChunkDecision(agent.clip(a + refinement), proposals, q, selected, refinement)


def best_of_edited(agent: ActorCritic, editor, base_sample, obs, k: int, selection, generator, edit_scale: float,
                   noise_scale: float) -> ChunkDecision:
    """QAM's FEdit `sample_actions` with best_of_n = k: every base sample edited, the edited chunk with the highest
    critic mean kept. `proposals` are the base samples, `q_values` the edited chunks' Q, `refinement` the edit."""
    B, D = obs.shape[0], agent.chunk_dim
    obs_k = obs.repeat_interleave(k, dim=0)
    base = base_sample(obs_k, standard_normal(B, (k, D), generator, obs.device).view(B * k, D))
    noise = noise_scale * standard_normal(B, (k, D), generator, obs.device).view(B * k, D)
    edited = agent.clip(base + edit_scale * editor.sample(obs_k, base, noise)[0]).view(B, k, D)
    q = agent.q_mean(obs_k, edited.view(B * k, D)).view(B, k)
    selected = agent.select(q, selection or agent.cfg.selection, generator)
    rows = torch.arange(B, device=obs.device)
    proposals, action = base.view(B, k, D), edited[rows, selected]
    return ChunkDecision(action, proposals, q, selected, action - proposals[rows, selected])
