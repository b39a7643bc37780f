"""Each method's own knobs, under its name: the fields only that method reads, and their checks.

`trainer.config.AgentConfig` inherits them beside the knobs every method shares, so a config, a checkpoint and
`--agent.x` stay one flat namespace. They live here, not in the agent files, because a config is read where torch
is not loaded (`preflow --help`, `preflow eval --help`, the YAML defaults); the agent files import torch.
Each knob's description is written here once, on its field (trainer/field_help.py): the CLI help and the policy
node's parameter descriptions are made from it.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

from trainer.errors import ConfigError
from trainer.field_help import described

REFINEMENTS = ("flow", "gaussian", "none")
EDITOR_SELECTIONS = ("edited", "proposals")


# ---- preflow (agents/preflow.py) ----
@dataclass
class PReFlowKnobs:
    """The knobs only PReFlow reads (paper App. hparams, Table tab:app-domain)."""

    refinement: str = described("flow", "the refinement's family: flow (the conditional flow), gaussian (a Gaussian "
                                        "editor in its place, App. abl-edit-family) or none (delta = 0)",
                                REFINEMENTS)
    delta: float = described(0.1, "refinement scale: the chunk run is a~ = a + delta * y (Eq. refinement-policy); "
                                  "0 = the behavior flow's proposal unrefined")
    tau: float = described(3.0, "inverse temperature of the refinement's tilt exp(tau Q) (Eq. conditional-target; "
                                "fixed, or the initial value when auto_tau)")
    auto_tau: bool = described(False, "adapt tau toward dispersion_target (App. autotau)")
    dispersion_target: float = described(2.0, "auto_tau's target dispersion c")

    def check_preflow_knobs(self) -> None:
        if self.refinement not in REFINEMENTS:
            raise ConfigError(f"refinement must be one of {REFINEMENTS}, got {self.refinement!r}")
        if self.tau <= 0:
            raise ConfigError(f"tau must be > 0, got {self.tau}")
        if self.delta < 0:
            raise ConfigError(f"delta must be >= 0, got {self.delta}")


# ---- qam (agents/qam.py) ----
@dataclass
class QAMKnobs:
    """The knob only QAM reads (docs/qam-reference.md §8). QAM-E adds the editor's `edit_scale` (`EditorKnobs`)."""

    qam_inv_temp: float = described(1.0, "QAM's inverse temperature (docs/qam-reference.md §8: 1 on cube-double "
                                          "and scene)")


# ---- editor (agents/editor.py; also QAM-E's editor) ----
@dataclass
class EditorKnobs:
    """The Gaussian editor's knobs (FEdit, and QAM-E on top of QAM)."""

    edit_scale: float = described(0.0, "the Gaussian editor's scale (QAM-E, FEdit); 0 = no editor")
    editor_selection: str = described("edited", "at K > 1: edited (edit all K, act with the best edited chunk by Q: "
                                                "QAM's best_of_n) or proposals (the best proposal by Q, then edit it)",
                                      EDITOR_SELECTIONS)

    def check_editor_knobs(self) -> None:
        if getattr(self, "method", None) == "editor" and self.edit_scale <= 0:
            raise ConfigError(f"the editor method needs edit_scale > 0, got {self.edit_scale}")
        if self.editor_selection not in EDITOR_SELECTIONS:
            raise ConfigError(f"editor_selection must be one of {EDITOR_SELECTIONS}, got {self.editor_selection!r}")


# Each method's own knob groups: what it reads beside the shared knobs (QAM-E is QAM with the editor on top).
OWN_KNOBS = {"preflow": (PReFlowKnobs,), "qam": (QAMKnobs, EditorKnobs), "editor": (EditorKnobs,)}


def reads(method: str, knob: str) -> bool:
    """Whether `method` reads the agent knob `knob` (a field name): every shared knob, and its own groups' knobs.
    A study comparing methods shows a knob only where it acts (FEdit has no tau, PReFlow no edit scale)."""
    owners = [group for groups in OWN_KNOBS.values() for group in groups if knob in {f.name for f in fields(group)}]
    return not owners or any(group in OWN_KNOBS[method] for group in owners)
