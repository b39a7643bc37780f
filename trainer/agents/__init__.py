"""Methods by name: the one registry of agent classes, and the `--method` presets that pick a class and the
config fields that define the variant.

    preflow            PReFlow: flow refinement (the paper's method)
    preflow-gaussian   learned diagonal Gaussian refinement, same objective (App. abl-edit-family)
    preflow-none       no refinement, delta = 0 (proposal selection only)
    qam                QAM: adjoint matching against the behavior flow
    qam-e              QAM-E: QAM + Gaussian editor (edit_scale 0.1 unless set)
    editor             FEdit/EXPO: Gaussian editor on the behavior flow (edit_scale 0.2 unless set)

One agent file per method (`preflow.py`, `qam.py`, `editor.py`; shared losses in `base.py`), each method's own
knobs in `knobs.py`. This package imports no torch: an agent's module is imported only when `agent_class` is
called, so a config (trainer/config.py takes its method names from here) and `preflow --help` stay light.
"""
from __future__ import annotations

import importlib

# method name -> "module:class" of its agent; the class's own `method` attribute is the same name (tested)
AGENT_CLASSES = {"preflow": "trainer.agents.preflow:PReFlowAgent",
                 "qam": "trainer.agents.qam:QAMAgent",
                 "editor": "trainer.agents.editor:EditorAgent"}
METHOD_NAMES = tuple(AGENT_CLASSES)

# --method NAME -> config overrides (applied before the user's own overrides)
METHODS: dict[str, dict] = {
    "preflow": {"agent.method": "preflow", "agent.refinement": "flow"},
    "preflow-gaussian": {"agent.method": "preflow", "agent.refinement": "gaussian"},
    "preflow-none": {"agent.method": "preflow", "agent.refinement": "none"},
    "qam": {"agent.method": "qam", "agent.edit_scale": 0.0},
    "qam-e": {"agent.method": "qam", "agent.edit_scale": 0.1},
    "editor": {"agent.method": "editor", "agent.edit_scale": 0.2},
}


def agent_class(method: str) -> type:
    """The agent class of `method` (imports its module, and with it torch, on first use)."""
    module, _, name = AGENT_CLASSES[method].partition(":")
    return getattr(importlib.import_module(module), name)


def make_agent(obs_dim: int, action_dim: int, cfg, action_low: float = -1.0, action_high: float = 1.0):
    return agent_class(cfg.method)(obs_dim, action_dim, cfg, action_low, action_high)
