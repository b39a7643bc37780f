"""Typed configs: plain dataclasses, per-domain YAML defaults, dotted command-line overrides.

Precedence: dataclass defaults < `trainer/configs/<domain>.yaml` < `--config FILE` < `--agent.x=V`.
Imports no torch (nor does anything it imports), so reading a config, and every command's `--help`, stays light.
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

    method: str = "preflow"        # preflow | qam (edit_scale > 0: QAM-E) | editor (FEdit/EXPO); see agents/
    hidden: tuple[int, ...] = (512, 512, 512, 512)  # every MLP's hidden layers (critic, both flows)
    activation: str = "gelu_tanh"  # gelu_tanh (Flax/QAM) | gelu (exact erf GELU; faster on CPU, networks.py)
    precision: str = "fp32"        # compute precision of hidden layers: fp32 | bf16 | auto (trainer/precision.py)
    num_critics: int = 10          # critic ensemble size M
    flow_steps: int = 10           # Euler steps of both the behavior and the refinement flow
    horizon: int = 5               # action chunk length h
    discount: float = 0.99         # gamma; the bootstrap uses gamma**h
    rho: float = 0.5               # pessimism: target = mean - rho * std of the target ensemble
    kappa: float = 0.5             # expectile of the TD loss (0.5 = squared error)
    num_proposals: int = 1         # K proposals at action time (selection by Q; every method can use it)
    selection: str = "argmax"      # argmax | softmax (w ~ exp(tau Q)) | uniform
    lr: float = 3e-4
    target_ema: float = 0.005      # Polyak rate of the target critic
    grad_clip: float = 1.0         # global grad-norm clip over all modules (QAM); 0 disables
    clip_per_module: bool = False  # clip critic/behavior/refinement separately instead of jointly
    action_noise: float = 1.0      # scale of the noise PReFlow's refinement (y0) and FEdit's editor sample
                                   # with, when acting and in the TD target's action; 1 = the papers', 0 =
                                   # their noise-free path. Training's own samples always use full noise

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
    env: str = "cube-single-play-singletask-task1-v0"
    dataset_path: str | None = None   # an OGBench .npz (its -val.npz beside it)
    dataset_dir: str = "~/.ogbench/data"  # used when dataset_path is not given
    out: str = "runs/preflow"         # run directory: metrics.csv, tensorboard/, checkpoints/
    seed: int = 0
    steps: int = 1_000_000            # offline gradient steps
    online_steps: int = 0             # online env steps after the offline phase (QAM: 500K)
    online_warmup: int = 5_000        # env steps before online updates start (QAM's start_training)
    utd: float = 1.0                  # gradient updates per online env step (0.25: one update every 4 steps)
    online_share: float | None = None  # fraction of each online batch from the online transitions (RLPD);
                                      # None = uniform over offline + online (QAM)
    online_delta: float | None = None  # refinement scale for the online phase (paper's delta_online)
    batch_size: int = 256
    eval_interval: int = 50_000
    eval_episodes: int = 50
    log_interval: int = 1_000
    save_interval: int = 10_000
    snapshot_interval: int = 0        # also keep a policy-only copy every N steps in snapshots/ (0 = never),
                                      # so a checkpoint can be chosen afterwards on validation seeds
    threads: int = 0                  # torch intra-op threads (0 = torch default)
    device: str = "auto"              # auto (CUDA when present) | cpu | cuda | cuda:N; recorded as resolved
    cuda_graph: bool = True           # on CUDA, replay the update as one captured CUDA graph (trainer/update.py)
    eval_batch: int = 1               # evaluation episodes stepped side by side, one batched decision per tick
    init_checkpoint: str | None = None  # start from this checkpoint's weights and agent config (fine-tune;
                                        # from recorded episodes: `preflow finetune`, preflow_ros/bags/finetune.py)
    agent: AgentConfig = field(default_factory=AgentConfig)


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
