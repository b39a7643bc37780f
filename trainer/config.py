"""Typed configs: plain dataclasses, per-domain YAML defaults, dotted command-line overrides.

Precedence: dataclass defaults < `trainer/configs/<domain>.yaml` < `--config FILE` < `--agent.x=V`.
Imports no torch (nor does anything it imports), so reading a config, and every command's `--help`, stays light.
Every field carries its description (`described`, trainer/field_help.py): the one text `--help` and the policy
node's parameters show.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from trainer.agents import METHOD_NAMES
from trainer.agents.knobs import EditorKnobs, PReFlowKnobs, QAMKnobs
from trainer.envs import parse_env_name
from trainer.errors import ConfigError
from trainer.field_help import described, fields_epilog

CONFIG_DIR = Path(__file__).parent / "configs"
ACTIVATION_NAMES = ("gelu_tanh", "gelu")
SELECTIONS = ("argmax", "softmax", "uniform")
PRECISIONS = ("fp32", "bf16", "auto")  # resolved and applied by trainer/precision.py


@dataclass
class AgentConfig(EditorKnobs, QAMKnobs, PReFlowKnobs):
    """An agent's hyperparameters: the knobs every method shares, here, and each method's own, declared under
    its name in trainer/agents/knobs.py (`PReFlowKnobs`, `QAMKnobs`, `EditorKnobs`) and inherited, so a config, a
    checkpoint and `--agent.x` stay one flat namespace (paper App. hparams, Table tab:app-domain; docs/qam-reference.md
    §8)."""

    method: str = described("preflow", "the method: preflow, qam (edit_scale > 0: QAM-E) or editor (FEdit/EXPO); "
                                       "trainer/agents/", METHOD_NAMES)
    hidden: tuple[int, ...] = described((512, 512, 512, 512), "every MLP's hidden layer widths (critic, both flows)")
    activation: str = described("gelu_tanh", "gelu_tanh (Flax's, QAM's) or gelu (exact erf GELU; faster on CPU, "
                                             "trainer/networks.py)", ACTIVATION_NAMES)
    precision: str = described("fp32", "compute precision of the hidden layers: bf16 needs AMX/AVX512-BF16 or a GPU; "
                                       "auto picks bf16 where supported (trainer/precision.py)", PRECISIONS)
    num_critics: int = described(10, "critic ensemble size M")
    flow_steps: int = described(10, "Euler steps of both the behavior and the refinement flow")
    horizon: int = described(5, "action chunk length h")
    discount: float = described(0.99, "gamma; a chunk's bootstrap uses gamma**h")
    rho: float = described(0.5, "pessimism: the TD target is mean - rho * std over the target ensemble")
    kappa: float = described(0.5, "expectile of the TD loss (0.5 = squared error)")
    num_proposals: int = described(1, "K behavior proposals per decision, one chosen by Q (every method can use it)")
    selection: str = described("argmax", "how a proposal is chosen: argmax of Q, softmax (w ~ exp(tau Q)) or "
                                         "uniform", SELECTIONS)
    lr: float = described(3e-4, "Adam learning rate of every module")
    target_ema: float = described(0.005, "Polyak rate of the target critic")
    grad_clip: float = described(1.0, "global grad-norm clip over all modules (QAM's); 0 = none")
    clip_per_module: bool = described(False, "clip the critic, behavior and refinement gradients separately instead "
                                             "of jointly")
    action_noise: float = described(1.0, "scale of the noise PReFlow's refinement (y0) and FEdit's editor sample "
                                         "with, when acting and in the TD target's action: 1 = the papers', 0 = "
                                         "their noise-free path (training's own samples always use full noise)")

    def __post_init__(self):
        self.hidden = tuple(int(h) for h in self.hidden)
        if self.method not in METHOD_NAMES:
            raise ConfigError(f"method must be one of {METHOD_NAMES}, got {self.method!r}")
        if self.activation not in ACTIVATION_NAMES:
            raise ConfigError(f"activation must be one of {ACTIVATION_NAMES}, got {self.activation!r}")
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.selection not in SELECTIONS:
            raise ConfigError(f"selection must be one of {SELECTIONS}, got {self.selection!r}")
        for name in ("num_critics", "flow_steps", "horizon", "num_proposals"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.action_noise < 0:
            raise ConfigError(f"action_noise must be >= 0, got {self.action_noise}")
        if not 0 < self.kappa < 1:
            raise ConfigError(f"kappa must be in (0, 1), got {self.kappa}")
        self.check_preflow_knobs()
        self.check_editor_knobs()


@dataclass
class TrainConfig:
    env: str = described("cube-single-play-singletask-task1-v0", "OGBench single-task env (short forms like "
                                                                  "cube-double-task1 work)")
    dataset_path: str | None = described(None, "the training .npz (its -val.npz beside it)")
    dataset_dir: str = described("~/.ogbench/data", "directory of <dataset>.npz files, used without dataset_path")
    out: str = described("runs/preflow", "run directory: metrics.csv, eval.csv, tensorboard/, checkpoint/")
    seed: int = described(0, "seeds the networks, the sampler and the training episodes")
    steps: int = described(1_000_000, "offline gradient steps")
    online_steps: int = described(0, "online env steps after the offline phase (QAM: 500K)")
    online_warmup: int = described(5_000, "online env steps before online updates start (QAM's start_training)")
    utd: float = described(1.0, "gradient updates per online env step (0.25: one update every 4 steps)")
    online_share: float | None = described(None, "fraction of each online batch drawn from the online transitions "
                                                 "(RLPD); null = uniform over offline + online (QAM)")
    online_delta: float | None = described(None, "refinement scale of the online phase (the paper's delta_online); "
                                                 "null = agent.delta")
    batch_size: int = described(256, "transitions per gradient step")
    eval_interval: int = described(50_000, "evaluate every N gradient steps offline, N env steps online")
    eval_episodes: int = described(50, "episodes per training evaluation (validation seeds 10000+)")
    log_interval: int = described(1_000, "steps between metrics.csv rows")
    save_interval: int = described(10_000, "steps between resumable checkpoints")
    snapshot_interval: int = described(0, "also keep a policy-only copy every N steps in snapshots/, so a checkpoint "
                                          "can be chosen afterwards on validation seeds; 0 = never")
    threads: int = described(0, "torch intra-op threads; 0 = torch's default (all cores)")
    device: str = described("auto", "where to compute: auto (CUDA when present, else the CPU), cpu, cuda or cuda:N")
    cuda_graph: bool = described(True, "on CUDA, replay the update as one captured CUDA graph (trainer/update.py)")
    eval_batch: int = described(1, "evaluation episodes stepped side by side, one batched decision per tick (for a "
                                   "GPU; the same episodes and noise streams as 1, decided alike to float rounding)")
    init_checkpoint: str | None = described(None, "start from this checkpoint's weights and agent config (fine-tune; "
                                                  "from recorded episodes: preflow finetune)")
    agent: AgentConfig = field(default_factory=AgentConfig)


def overrides_help() -> str:
    """Every field a training command line can set, each with its default and description."""
    return fields_epilog([("run config (--NAME V)", TrainConfig, ""),
                          ("agent, every method (--agent.NAME V)", AgentConfig, "agent."),
                          ("agent, PReFlow (trainer/agents/preflow.py)", PReFlowKnobs, "agent."),
                          ("agent, QAM (trainer/agents/qam.py)", QAMKnobs, "agent."),
                          ("agent, the Gaussian editor: FEdit, QAM-E (trainer/agents/editor.py)", EditorKnobs,
                           "agent.")])


def _cast(value: str, like: Any) -> Any:
    if isinstance(like, bool):
        if value.lower() in ("1", "true", "yes", "on"):
            return True
        if value.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"expected a boolean, got {value!r}")
    if isinstance(like, tuple):
        return tuple(int(v) for v in value.strip("()[] ").split(",") if v)
    if isinstance(like, (int, float)) and not isinstance(like, bool):
        return type(like)(float(value)) if isinstance(like, int) and float(value).is_integer() else type(like)(value)
    return value


def apply_overrides(cfg: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """Apply {'steps': 10, 'agent.delta': 0.2} (values may be strings from the CLI). Unknown keys raise."""
    top = {f.name for f in dataclasses.fields(TrainConfig)}
    agent_fields = {f.name for f in dataclasses.fields(AgentConfig)}
    agent_updates, top_updates = {}, {}
    for key, value in overrides.items():
        key = key.replace("-", "_")
        section, _, name = key.rpartition(".")
        if section == "agent" and name in agent_fields:
            like = getattr(cfg.agent, name)
            agent_updates[name] = _cast(value, like) if isinstance(value, str) else value
        elif section == "" and name in top and name != "agent":
            like = getattr(cfg, name)
            if name in ("online_delta", "online_share") and isinstance(value, str):
                like = 0.0
            top_updates[name] = _cast(value, like) if isinstance(value, str) and like is not None else value
        else:
            raise ConfigError(f"unknown config key {key!r}; valid: {sorted(top - {'agent'})} and "
                             f"agent.{{{', '.join(sorted(agent_fields))}}}")
    agent = dataclasses.replace(cfg.agent, **agent_updates)
    return dataclasses.replace(cfg, agent=agent, **top_updates)


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def domain_defaults(domain: str) -> dict[str, Any]:
    path = CONFIG_DIR / f"{domain}.yaml"
    return flatten(yaml.safe_load(path.read_text()) or {}) if path.exists() else {}


def build_config(env: str | None = None, config_file: str | None = None,
                 overrides: dict[str, Any] | None = None) -> TrainConfig:
    overrides = dict(overrides or {})
    if config_file and not Path(config_file).is_file():
        raise ConfigError(f"config file not found: {config_file}")
    file_values = flatten(yaml.safe_load(Path(config_file).read_text()) or {}) if config_file else {}
    env = env or file_values.get("env") or TrainConfig.env
    spec = parse_env_name(env)
    merged = {**domain_defaults(spec.domain), **file_values, **overrides, "env": spec.name}
    return apply_overrides(TrainConfig(), merged)


def to_dict(cfg) -> dict[str, Any]:
    d = dataclasses.asdict(cfg)
    if "hidden" in d:
        d["hidden"] = list(d["hidden"])
    if "agent" in d:
        d["agent"]["hidden"] = list(d["agent"]["hidden"])
    return d


def agent_config_from_dict(d: dict[str, Any]) -> AgentConfig:
    known = {f.name for f in dataclasses.fields(AgentConfig)}
    unknown = set(d) - known
    if unknown:
        raise ConfigError(f"unknown agent config keys {sorted(unknown)}")
    return AgentConfig(**d)
