"""Methods by name. `--method` picks a class and the config fields that define the variant.

    preflow            PReFlow: flow refinement (the paper's method)
    preflow-gaussian   learned diagonal Gaussian refinement, same objective (App. abl-edit-family)
    preflow-none       no refinement, delta = 0 (proposal selection only)
    qam                QAM: adjoint matching against the behavior flow
    qam-e              QAM-E: QAM + Gaussian editor (edit_scale 0.1 unless set)
    editor             FEdit/EXPO: Gaussian editor on the behavior flow (edit_scale 0.2 unless set)
"""
from __future__ import annotations

from trainer.agents.base import ActorCritic
from trainer.agents.editor import EditorAgent, EditorKnobs
from trainer.agents.preflow import PReFlowAgent, PReFlowKnobs
from trainer.agents.qam import QAMAgent, QAMKnobs

# The one registry of methods: each agent class names its method and owns its knobs (a dataclass in its
# file: `PReFlowKnobs`, `QAMKnobs`, `EditorKnobs`); trainer/config.py's AgentConfig is the shared knobs
# plus these, and takes its method names from here.
AGENT_CLASSES: dict[str, type[ActorCritic]] = {cls.method: cls for cls in (PReFlowAgent, QAMAgent, EditorAgent)}
METHOD_NAMES = tuple(AGENT_CLASSES)
METHOD_KNOBS = (PReFlowKnobs, QAMKnobs, EditorKnobs)

# --method NAME -> config overrides (applied before the user's own overrides)
METHODS: dict[str, dict] = {
    "preflow": {"agent.method": "preflow", "agent.refinement": "flow"},
    "preflow-gaussian": {"agent.method": "preflow", "agent.refinement": "gaussian"},
    "preflow-none": {"agent.method": "preflow", "agent.refinement": "none"},
    "qam": {"agent.method": "qam", "agent.edit_scale": 0.0},
    "qam-e": {"agent.method": "qam", "agent.edit_scale": 0.1},
    "editor": {"agent.method": "editor", "agent.edit_scale": 0.2},
}


def make_agent(obs_dim: int, action_dim: int, cfg, action_low: float = -1.0, action_high: float = 1.0):
    return AGENT_CLASSES[cfg.method](obs_dim, action_dim, cfg, action_low, action_high)
