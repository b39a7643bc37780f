"""Policy checkpoints: a directory with `model.safetensors` + `config.json` (never pickle).

    ckpt/
      config.json          schema version, env, dims, bounds, agent config, step, dataset id
      model.safetensors    every agent tensor (behavior flow, critic, target critic, refiner, log tau)
      train_state.safetensors / train_state.json   optimizer moments, RNG states (only for --resume)

Saving is atomic: everything is written and fsynced into a temporary sibling directory, which is
then renamed over the old one, so a killed process leaves either the old or the new checkpoint.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from trainer.agents import make_agent
from trainer.agents.base import ActorCritic
from trainer.atomic import atomic_dir, fsync_file
from trainer.config import agent_config_from_dict, to_dict
from trainer.errors import ConfigError, UserError

SCHEMA_VERSION = 1
FORMAT = "preflow-checkpoint"


class CheckpointError(UserError, ValueError):
    """A checkpoint is missing, corrupt, from another schema version, or does not fit its config."""


def _atomic_dir_write(target: Path, files: dict[str, Any]) -> None:
    with atomic_dir(target) as tmp:
        for name, payload in files.items():
            if isinstance(payload, dict) and all(isinstance(v, torch.Tensor) for v in payload.values()):
                save_file({k: v.detach().cpu().contiguous() for k, v in payload.items()}, str(tmp / name))
            else:
                (tmp / name).write_bytes(json.dumps(payload, indent=2).encode())
            fsync_file(tmp / name)


def policy_config(agent: ActorCritic, env: str, step: int, dataset_id: str | None,
                  provenance: dict | None = None) -> dict[str, Any]:
    cfg = agent.cfg
    return {**({"provenance": provenance} if provenance else {}),
        "format": FORMAT, "schema_version": SCHEMA_VERSION, "method": agent.method,
        "env": env, "obs_dim": agent.obs_dim, "action_dim": agent.action_dim, "horizon": cfg.horizon,
        "action_low": agent.action_low, "action_high": agent.action_high,
        "num_proposals": cfg.num_proposals, "auto_tau": cfg.auto_tau, "flow_steps": cfg.flow_steps,
        "hidden": list(cfg.hidden), "num_critics": cfg.num_critics, "step": step, "dataset_id": dataset_id,
        **agent.summary(), "agent": to_dict(cfg),
    }


def save_checkpoint(path: str | Path, agent: ActorCritic, env: str, step: int, dataset_id: str | None = None,
                    train_state: dict[str, Any] | None = None, provenance: dict | None = None) -> Path:
    """Write a checkpoint directory atomically. `train_state` = {'tensors': {...}, 'meta': {...}}."""
    files: dict[str, Any] = {"model.safetensors": dict(agent.state_dict()),
                             "config.json": policy_config(agent, env, step, dataset_id, provenance)}
    if train_state is not None:
        files["train_state.safetensors"] = train_state["tensors"]
        files["train_state.json"] = train_state["meta"]
    _atomic_dir_write(Path(path), files)
    return Path(path)


# Policies shipped inside the package, loadable by name wherever a checkpoint path is accepted
# (`preflow eval --checkpoint NAME`, `policy_node -p checkpoint:=NAME`, `preflow demo --checkpoint NAME`).
# The first is the embedded default.
PACKAGE_DIR = Path(__file__).parent
SHIPPED_POLICIES: dict[str, Path] = {name: PACKAGE_DIR / "policies" / name
                                     for name in ("cube-single-task1", "scene-task1", "cube-double-task1")}


def resolve_checkpoint(name_or_path: str | Path) -> Path:
    """A shipped policy's name -> its directory (names win over paths); any other value is a path.
    A bare word that is neither a shipped name nor an existing path lists the valid names."""
    text = str(name_or_path)
    if text in SHIPPED_POLICIES:
        return SHIPPED_POLICIES[text]
    path = Path(text).expanduser()
    if not path.exists() and "/" not in text and not text.startswith("."):
        raise CheckpointError(f"no shipped policy named {text!r} and no such checkpoint directory; shipped "
                              f"policies: {', '.join(SHIPPED_POLICIES)}")
    return path


def read_config(path: str | Path) -> dict[str, Any]:
    path = resolve_checkpoint(path)
    cfg_path = path / "config.json"
    if not cfg_path.exists():
        raise CheckpointError(f"not a checkpoint: {path} has no config.json")
    try:
        cfg = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{cfg_path} is not valid JSON: {e}") from e
    if cfg.get("format") != FORMAT:
        raise CheckpointError(f"{cfg_path}: not a {FORMAT} (format={cfg.get('format')!r})")
    if cfg.get("schema_version") != SCHEMA_VERSION:
        raise CheckpointError(f"{cfg_path}: schema version {cfg.get('schema_version')} is not supported "
                              f"(this build reads version {SCHEMA_VERSION})")
    return cfg


def _load_tensors(file: Path) -> dict[str, torch.Tensor]:
    if not file.exists():
        raise CheckpointError(f"checkpoint file missing: {file}")
    try:
        return load_file(str(file))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{file} is corrupt or truncated ({e})") from e


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[ActorCritic, dict[str, Any]]:
    """Rebuild the agent from config.json and load weights, validating every tensor's shape; the weights are
    device-free, so a checkpoint from any device loads on `device`."""
    path = resolve_checkpoint(path)
    cfg = read_config(path)
    try:
        agent_cfg = agent_config_from_dict(cfg["agent"])
        agent = make_agent(cfg["obs_dim"], cfg["action_dim"], agent_cfg, cfg["action_low"], cfg["action_high"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}/config.json does not describe a valid agent: {e}") from e
    tensors = _load_tensors(path / "model.safetensors")
    expected = agent.state_dict()
    missing, unexpected = sorted(set(expected) - set(tensors)), sorted(set(tensors) - set(expected))
    wrong = [f"{k}: file {tuple(tensors[k].shape)} vs config {tuple(v.shape)}"
             for k, v in expected.items() if k in tensors and tensors[k].shape != v.shape]
    if missing or unexpected or wrong:
        raise CheckpointError(f"{path}: weights do not match config.json: missing={missing[:5]} "
                              f"unexpected={unexpected[:5]} shape mismatches={wrong[:5]}")
    agent.load_state_dict(tensors)
    return agent.to(device).eval(), cfg


def load_train_state(path: str | Path) -> dict[str, Any] | None:
    path = Path(path)
    if not (path / "train_state.json").exists():
        return None
    return {"tensors": _load_tensors(path / "train_state.safetensors"),
            "meta": json.loads((path / "train_state.json").read_text())}


# ---- optimizer state <-> flat tensors (safetensors holds tensors only) ----
def optimizer_to_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for idx, state in sd["state"].items():
        for key, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"opt.{idx}.{key}"] = value.clone()
            else:
                scalars[f"{idx}.{key}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_tensors(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    state: dict[int, dict] = {}
    for name, value in tensors.items():
        if name.startswith("opt."):
            _, idx, key = name.split(".", 2)
            state.setdefault(int(idx), {})[key] = value
    for name, value in meta.get("scalars", {}).items():
        idx, key = name.split(".", 1)
        state.setdefault(int(idx), {})[key] = value
    # How the optimizer runs (fused, capturable for CUDA graphs) is this device's, not the saving machine's.
    kernels = [{k: g[k] for k in DEVICE_OPTIONS if k in g} for g in opt.param_groups]
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    for group, own in zip(opt.param_groups, kernels):
        group.update(own)


DEVICE_OPTIONS = ("fused", "foreach", "capturable", "differentiable")


def run_checkpoints(name_or_path: str, all_snapshots: bool) -> list[Path]:
    """A checkpoint (shipped name or directory) -> [it]; a run directory -> [its checkpoint], or with
    `all_snapshots` every snapshots/step_* and the checkpoint, in step order (one per step)."""
    path = resolve_checkpoint(name_or_path)
    if (path / "config.json").exists():
        if all_snapshots:
            raise ConfigError(f"--all-snapshots needs a run directory (with snapshots/), {path} is one checkpoint")
        return [path]
    found = sorted(path.glob("snapshots/step_*")) if all_snapshots else []
    found += [path / "checkpoint"] if (path / "checkpoint" / "config.json").exists() else []
    if not found:
        raise CheckpointError(f"{path} is neither a checkpoint (no config.json) nor a run directory "
                              f"(no checkpoint/{' or snapshots/step_*' if all_snapshots else ''})")
    by_step = {read_config(p)["step"]: p for p in reversed(found)}  # a snapshot wins over the same-step checkpoint
    return [by_step[k] for k in sorted(by_step)]
