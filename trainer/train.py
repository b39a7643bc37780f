"""Offline training with periodic evaluation, checkpoints and `--resume`.

    preflow train --env cube-single-play-singletask-task1-v0 --dataset-path data/cube-single-play-v0.npz \
        --steps 20000 --out runs/cs1

Writes into the run directory: `config.yaml` (resolved), `metrics.csv` (training losses), `eval.csv`
(success rate with 95% CI), `tensorboard/`, `checkpoint/` (the latest, atomic, with optimizer and
RNG state so a killed run continues with `--resume`), and `summary.json`.
"""
from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from tqdm import tqdm

from trainer.agents.preflow import PReFlowAgent
from trainer.checkpoint import (load_checkpoint, load_train_state, optimizer_from_tensors, optimizer_to_tensors,
                                save_checkpoint)
from trainer.config import TrainConfig, to_dict
from trainer.data.dataset import ChunkSampler, load_task_datasets
from trainer.evaluation import evaluate
from trainer.policy import Policy
from trainer.update import make_optimizer, update_step


class CsvLog:
    """Append-only CSV whose columns are fixed by its first row; on resume rows after `keep_until` go."""

    def __init__(self, path: Path, keep_until: int | None = None):
        self.path, self.columns = path, None
        if path.exists() and keep_until is not None:
            with open(path) as f:
                rows = [r for r in csv.DictReader(f) if int(float(r["step"])) <= keep_until]
            self.columns = list(rows[0].keys()) if rows else None
            self._rewrite(rows)
        elif path.exists():
            path.unlink()

    def _rewrite(self, rows):
        with open(self.path, "w", newline="") as f:
            if self.columns:
                w = csv.DictWriter(f, self.columns)
                w.writeheader()
                w.writerows(rows)

    def write(self, row: dict) -> None:
        new = self.columns is None
        if new:
            self.columns = list(row.keys())
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, self.columns, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)


def _tensorboard(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional at run time
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))


def _train_state(optimizer, step: int, sample_gen: torch.Generator) -> dict:
    tensors, meta = optimizer_to_tensors(optimizer)
    tensors["rng.torch"] = torch.get_rng_state()
    tensors["rng.sampler"] = sample_gen.get_state()
    return {"tensors": tensors, "meta": {**meta, "step": step}}


def _restore(run_dir: Path, agent, optimizer, sample_gen) -> int:
    ckpt = run_dir / "checkpoint"
    state = load_train_state(ckpt)
    if state is None:
        raise FileNotFoundError(f"--resume: no resumable checkpoint in {ckpt}")
    loaded, _ = load_checkpoint(ckpt)
    agent.load_state_dict(loaded.state_dict())
    optimizer_from_tensors(optimizer, state["tensors"], state["meta"])
    torch.set_rng_state(state["tensors"]["rng.torch"])
    sample_gen.set_state(state["tensors"]["rng.sampler"])
    return int(state["meta"]["step"])


def run_evaluation(agent, cfg: TrainConfig, step: int, eval_env) -> dict:
    agent.eval()
    policy = Policy(agent, {"env": cfg.env})
    result = evaluate(policy, cfg.env, cfg.eval_episodes, seed=cfg.seed * 100_000 + 10_000, env=eval_env,
                      progress=False)
    agent.train()
    lo, hi = result.success_ci95
    return {"step": step, "success": result.success_rate, "ci_low": lo, "ci_high": hi,
            "mean_length": result.mean_episode_length, "mean_return": result.mean_return}


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True) -> dict:
    from trainer.envs import make_env

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.out)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    train_data, val_data = load_task_datasets(cfg.env, cfg.dataset_path, cfg.dataset_dir)
    a = cfg.agent
    sampler = ChunkSampler.from_arrays(train_data, a.horizon, a.discount)
    val_sampler = ChunkSampler.from_arrays(val_data, a.horizon, a.discount)
    obs_dim, action_dim = train_data["observations"].shape[1], train_data["actions"].shape[1]
    agent = PReFlowAgent(obs_dim, action_dim, a)
    optimizer = make_optimizer(agent)
    sample_gen = torch.Generator().manual_seed(cfg.seed)
    start = _restore(run_dir, agent, optimizer, sample_gen) if resume else 0
    (run_dir / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    dataset_id = f"{Path(cfg.dataset_path).name if cfg.dataset_path else 'ogbench'}:{sampler.size}"

    metrics_log = CsvLog(run_dir / "metrics.csv", keep_until=start if resume else None)
    eval_log = CsvLog(run_dir / "eval.csv", keep_until=start if resume else None)
    tb = _tensorboard(run_dir)
    eval_env = make_env(cfg.env) if cfg.eval_episodes > 0 else None
    last_eval: dict = {}
    t0, step = time.time(), start
    bar = tqdm(range(start + 1, cfg.steps + 1), initial=start, total=cfg.steps, desc="train",
               disable=not progress, dynamic_ncols=True)
    for step in bar:
        info = update_step(agent, optimizer, sampler.sample(cfg.batch_size, sample_gen))
        if step % cfg.log_interval == 0 or step == cfg.steps:
            row = {"step": step, **{k: float(v) for k, v in info.items()},
                   "val/critic_loss": _val_critic_loss(agent, val_sampler, cfg.batch_size),
                   "time/steps_per_s": (step - start) / max(time.time() - t0, 1e-9)}
            metrics_log.write(row)
            if tb:
                for k, v in row.items():
                    tb.add_scalar(k, v, step)
            bar.set_postfix(critic=f"{row['critic/loss']:.3f}", q=f"{row['critic/q_mean']:.1f}",
                            succ=last_eval.get("success", float("nan")))
        if cfg.eval_episodes > 0 and (step % cfg.eval_interval == 0 or step == cfg.steps):
            last_eval = run_evaluation(agent, cfg, step, eval_env)
            eval_log.write(last_eval)
            if tb:
                tb.add_scalar("eval/success", last_eval["success"], step)
        if step % cfg.save_interval == 0 or step == cfg.steps:
            save_checkpoint(run_dir / "checkpoint", agent, cfg.env, step, dataset_id,
                            _train_state(optimizer, step, sample_gen))
    if tb:
        tb.close()
    summary = {"env": cfg.env, "steps": step, "run_dir": str(run_dir), "checkpoint": str(run_dir / "checkpoint"),
               "wall_time_s": time.time() - t0, "final_eval": last_eval}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


@torch.no_grad()
def _val_critic_loss(agent: PReFlowAgent, val_sampler: ChunkSampler, batch_size: int) -> float:
    """The training critic loss on a held-out batch (FQL's trick: same loss function, val data)."""
    loss, _ = agent.critic_loss(val_sampler.sample(batch_size))
    return float(loss)
