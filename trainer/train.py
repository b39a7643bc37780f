r"""Offline training, then optional online fine-tuning, with periodic evaluation, checkpoints, `--resume`.

    preflow train --env cube-single-play-singletask-task1-v0 --dataset-path data/cube-single-play-v0.npz \
        --steps 20000 --out runs/cs1                      # offline
    preflow train ... --steps 20000 --online-steps 10000   # offline, then online (QAM: docs/qam-reference.md §6)

The run directory holds `config.yaml` (resolved), `metrics.csv` (losses), `eval.csv` (success with
95% CI), `segments.jsonl` (each start or resume: step, precision, CPU), `tensorboard/`, `checkpoint/`
(the latest, atomic, with optimizer, RNG state, the training time so far and the online part of the
replay buffer, so a killed run continues with `--resume`) and `summary.json`.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch
import yaml
from tqdm import tqdm

from trainer.agents import make_agent
from trainer.agents.base import ActorCritic
from trainer.checkpoint import (
    load_checkpoint,
    load_train_state,
    optimizer_from_tensors,
    optimizer_to_tensors,
    save_checkpoint,
)
from trainer.config import TrainConfig, to_dict
from trainer.data.dataset import ChunkSampler, load_task_datasets
from trainer.device import device_name, resolve_device
from trainer.envs import make_env, parse_env_name
from trainer.errors import ConfigError
from trainer.evaluation import evaluate
from trainer.machine import machine_info
from trainer.policy import Policy
from trainer.precision import compute_precision, preferred_precision
from trainer.rollout import Step, chunk_steps
from trainer.run_lock import hold as hold_run_lock
from trainer.update import CapturedUpdate, EagerUpdate, make_optimizer

# Online episodes start at env seed seed * 100000 + 50000 + env step: off the evaluation seeds (tests
# 0+, validation seed * 100000 + 10000 + i), so no test or validation start state is trained on.
ONLINE_SEED_OFFSET = 50_000


class CsvLog:
    """Append-only CSV; on resume rows after `keep_until` go. A row with a new column (the online phase's
    env-step rate after offline rows) rewrites the file once with the wider header, earlier rows blank there."""

    def __init__(self, path: Path, keep_until: int | None = None):
        self.path, self.columns = path, None
        if path.exists() and keep_until is not None:
            with open(path) as f:
                rows = [r for r in csv.DictReader(f) if int(float(r["step"])) <= keep_until]
            self._rewrite(list(rows[0].keys()) if rows else None, rows)
        elif path.exists():
            path.unlink()

    def _rewrite(self, columns: list[str] | None, rows: list[dict]) -> None:
        self.columns = columns
        with open(self.path, "w", newline="") as f:
            if columns:
                w = csv.DictWriter(f, columns)
                w.writeheader()
                w.writerows(rows)

    def write(self, row: dict) -> None:
        if self.columns is None:
            self._rewrite(list(row.keys()), [])
        elif not set(row) <= set(self.columns):
            with open(self.path) as f:
                rows = list(csv.DictReader(f))
            self._rewrite(self.columns + [k for k in row if k not in self.columns], rows)
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.columns).writerow(row)


@dataclass
class Run:
    """Everything one training run carries between steps (the loop itself holds no hidden state)."""

    cfg: TrainConfig
    agent: ActorCritic
    optimizer: torch.optim.Optimizer
    replay: ChunkSampler          # offline data, then offline + online transitions
    val: ChunkSampler
    offline_size: int
    dataset_id: str
    run_dir: Path
    sample_gen: torch.Generator   # on the run's device: batches are drawn where the data lives
    update: object = None         # batch -> metrics: trainer/update.py's EagerUpdate or CapturedUpdate
    step: int = 0                 # gradient steps taken
    env_steps: int = 0            # online env steps taken
    last_eval: dict = field(default_factory=dict)
    metrics: CsvLog | None = None
    evals: CsvLog | None = None
    tb: object = None
    eval_env: object = None
    provenance: dict = field(default_factory=dict)  # recorded into the checkpoint (bags it learned from)
    seconds_before: float = 0.0   # training wall time of the earlier segments (a resumed run's)
    lock: object = None           # the run directory's lock (trainer/run_lock.py), held while this process trains
    started: float = field(default_factory=time.time)  # this segment's start

    @property
    def device(self) -> torch.device:
        return torch.device(self.cfg.device)

    @property
    def train_seconds(self) -> float:
        """Wall time spent training this run, summed over every segment (each `--resume` is one)."""
        return self.seconds_before + time.time() - self.started

    def log(self, info: dict, phase: str, extra: dict | None = None) -> dict:
        self.update.check()  # a captured update's deferred finiteness check, before anything is written
        row = {"step": self.step, "phase": phase, "env_steps": self.env_steps,
               **{k: float(v) for k, v in info.items()},
               "val/critic_loss": _val_critic_loss(self.agent, self.val, self.cfg.batch_size), **(extra or {})}
        self.metrics.write(row)
        if self.tb:
            for k, v in row.items():
                if isinstance(v, (int, float)):
                    self.tb.add_scalar(k, v, self.step)
        return row

    def evaluate(self, phase: str) -> dict:
        self.agent.eval()
        result = evaluate(Policy(self.agent, {"env": self.cfg.env}, device=self.device), self.cfg.env,
                          self.cfg.eval_episodes, seed=self.cfg.seed * 100_000 + 10_000, env=self.eval_env,
                          progress=False, batch=self.cfg.eval_batch)
        self.agent.train()
        lo, hi = result.success_ci95
        self.last_eval = {"step": self.step, "phase": phase, "env_steps": self.env_steps,
                          "success": result.success_rate, "ci_low": lo, "ci_high": hi,
                          "mean_length": result.mean_episode_length, "mean_return": result.mean_return}
        self.evals.write(self.last_eval)
        if self.tb:
            self.tb.add_scalar("eval/success", result.success_rate, self.step)
        return self.last_eval

    def save(self, phase: str) -> None:
        self.update.check()  # never checkpoint weights trained on a non-finite batch
        tensors, meta = optimizer_to_tensors(self.optimizer)
        tensors["rng.torch"] = torch.get_rng_state()
        tensors["rng.sampler"] = self.sample_gen.get_state()
        if self.device.type == "cuda":
            tensors["rng.cuda"] = torch.cuda.get_rng_state(self.device)
        meta["device"] = self.cfg.device
        for k, v in self.replay.rows(self.offline_size).items():  # the online part of the replay buffer
            tensors[f"replay.{k}"] = v
        meta.update(step=self.step, env_steps=self.env_steps, phase=phase, train_seconds=self.train_seconds)
        save_checkpoint(self.run_dir / "checkpoint", self.agent, self.cfg.env, self.step, self.dataset_id,
                        {"tensors": tensors, "meta": meta}, provenance=self.provenance)

    def snapshot(self) -> None:
        """A policy-only copy (no optimizer or replay), kept beside the rolling resumable checkpoint."""
        save_checkpoint(self.run_dir / "snapshots" / f"step_{self.step:07d}", self.agent, self.cfg.env, self.step,
                        self.dataset_id, provenance=self.provenance)


def _tensorboard(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional at run time
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))


def _restore(run: Run) -> None:
    ckpt = run.run_dir / "checkpoint"
    state = load_train_state(ckpt)
    if state is None:
        raise ConfigError(f"--resume: no resumable checkpoint in {ckpt}")
    loaded, _ = load_checkpoint(ckpt)
    _check_same_networks(run.cfg.agent, loaded.cfg, f"--resume {ckpt}",
                         f"resume with the run's own settings ({run.run_dir / 'config.yaml'})")
    run.agent.load_state_dict(loaded.state_dict())
    optimizer_from_tensors(run.optimizer, state["tensors"], state["meta"])
    torch.set_rng_state(state["tensors"]["rng.torch"])
    _restore_device_streams(run, state)
    online = {k.removeprefix("replay."): v for k, v in state["tensors"].items() if k.startswith("replay.")}
    if online and len(online["observations"]):
        run.replay.extend(online)
    run.step, run.env_steps = int(state["meta"]["step"]), int(state["meta"].get("env_steps", 0))
    run.seconds_before = float(state["meta"].get("train_seconds", 0.0))  # 0 for checkpoints older than the field


def _restore_device_streams(run: Run, state: dict) -> None:
    """The batch sampler's and the GPU's random streams. A run resumed on another kind of device (a CPU run
    continued on a GPU, or back) cannot take the other's generator state: its sampler is reseeded from the
    seed and step instead, so the continuation is deterministic, and segments.jsonl records the move."""
    saved_on = state["meta"].get("device", "cpu")
    if torch.device(saved_on).type == run.device.type:
        run.sample_gen.set_state(state["tensors"]["rng.sampler"])
        if "rng.cuda" in state["tensors"]:
            torch.cuda.set_rng_state(state["tensors"]["rng.cuda"], run.device)
    else:
        run.sample_gen.manual_seed(run.cfg.seed * 1_000_003 + int(state["meta"]["step"]))
        logging.getLogger("preflow").warning(
            f"--resume: the checkpoint was saved on {saved_on}, this run is on {run.cfg.device}: the batch "
            "sampler is reseeded from the seed and step (the weights, optimizer and replay carry over)")


STRUCTURAL_FIELDS = ("method", "hidden", "num_critics", "flow_steps", "horizon", "refinement", "activation",
                     "edit_scale", "auto_tau")


def _check_same_networks(run_cfg, ckpt_cfg, what: str, fix: str = "drop those overrides") -> None:
    """A clear error, before any weights are loaded, for a config whose networks the checkpoint cannot fill."""
    diff = {k: (getattr(run_cfg, k), getattr(ckpt_cfg, k)) for k in STRUCTURAL_FIELDS
            if getattr(run_cfg, k) != getattr(ckpt_cfg, k)}
    if diff:
        raise ConfigError(f"{what}: the run config changes the networks ("
                         + ", ".join(f"{k} {r!r} vs the checkpoint's {c!r}" for k, (r, c) in diff.items())
                         + f"); {fix}")


@dataclass
class TrainingData:
    """What a run learns from. `replay`: any sampler with `sample(batch_size, generator)`, `size` (and,
    for an online phase, `add`/`extend`/`sample_split`); `val`: a held-out sampler for the critic's
    validation loss; `offline_size`: how many of replay's rows existed before any online step. The
    trainer does not care where the rows came from: an OGBench dataset (`dataset_training_data`) or
    recorded episodes turned into chunk transitions (`preflow finetune`, in preflow_ros)."""

    replay: object
    val: object | None
    obs_dim: int
    action_dim: int
    offline_size: int
    dataset_id: str
    provenance: dict = field(default_factory=dict)  # recorded into the checkpoint


def dataset_training_data(cfg: TrainConfig) -> TrainingData:
    """The task's offline dataset as chunk transitions, with room for the online phase's."""
    a = cfg.agent
    train_data, val_data = load_task_datasets(cfg.env, cfg.dataset_path, cfg.dataset_dir)
    offline = ChunkSampler.from_arrays(train_data, a.horizon, a.discount, extra_capacity=cfg.online_steps,
                                       device=cfg.device)
    dataset_id = f"{Path(cfg.dataset_path).name if cfg.dataset_path else 'ogbench'}:{offline.size}"
    return TrainingData(offline, ChunkSampler.from_arrays(val_data, a.horizon, a.discount, device=cfg.device),
                        train_data["observations"].shape[1], train_data["actions"].shape[1], offline.size, dataset_id)


def _setup(cfg: TrainConfig, resume: bool, data_source: Callable[[TrainConfig], TrainingData]) -> Run:
    # 'auto' becomes what this machine runs, so config.yaml and the checkpoint record the real precision. A
    # recorded bf16 (config file, checkpoint) runs in fp32 where bf16 cannot; the CLI checked explicit requests.
    # 'auto' devices likewise; a device this machine lacks is an error here, before anything is written.
    device = resolve_device(cfg.device)
    source = f"checkpoint {cfg.init_checkpoint}" if cfg.init_checkpoint else "the run's config"
    precision = preferred_precision(cfg.agent.precision, device, source=f"{source} (agent.precision)")
    cfg = dataclasses.replace(cfg, device=device_name(device),
                              agent=dataclasses.replace(cfg.agent, precision=precision))
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    # Data first: a missing or bad dataset must not leave an empty run directory behind.
    data = data_source(cfg)
    if cfg.init_checkpoint:
        agent = load_checkpoint(cfg.init_checkpoint, device)[0]
        _check_same_networks(cfg.agent, agent.cfg, f"fine-tuning {cfg.init_checkpoint}")
        agent.cfg = cfg.agent  # the checkpoint's agent config with this run's overrides (lr, precision, ...)
    else:
        agent = make_agent(data.obs_dim, data.action_dim, cfg.agent).to(device)
    run_dir = Path(cfg.out)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = hold_run_lock(run_dir)  # before anything in it is read or written
    try:
        return _open_run(cfg, agent, data, run_dir, resume, lock)
    except BaseException:
        lock.close()
        raise


def _open_run(cfg: TrainConfig, agent: ActorCritic, data: TrainingData, run_dir: Path, resume: bool,
              lock) -> Run:
    device = torch.device(cfg.device)
    capture = cfg.cuda_graph and device.type == "cuda"
    run = Run(cfg, agent, make_optimizer(agent, capturable=capture), data.replay, data.val, data.offline_size,
              data.dataset_id, run_dir, torch.Generator(device).manual_seed(cfg.seed), provenance=data.provenance,
              lock=lock)
    if resume:
        _restore(run)
    if capture:  # the example batch only gives the graph its shapes: drawn off the run's sampler stream
        example = run.replay.sample(cfg.batch_size, torch.Generator(device).manual_seed(cfg.seed))
        run.update = CapturedUpdate(agent, run.optimizer, example)
    else:
        run.update = EagerUpdate(agent, run.optimizer)
    (run_dir / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    _record_segment(run, fresh=not resume)
    keep = run.step if resume else None
    run.metrics, run.evals = CsvLog(run_dir / "metrics.csv", keep), CsvLog(run_dir / "eval.csv", keep)
    run.tb = _tensorboard(run_dir)
    run.eval_env = make_env(cfg.env) if cfg.eval_episodes > 0 else None
    return run


def _record_segment(run: Run, fresh: bool) -> None:
    """One line per start or resume in `segments.jsonl`: where it began, at which precision, on which CPU. A
    run that moves between machines (a session on AVX2, the next with bf16 kernels) says so here, since
    config.yaml keeps only the latest segment's settings."""
    segment = {"started_at": datetime.now(timezone.utc).isoformat(timespec="seconds"), "step": run.step,
               "env_steps": run.env_steps, "precision": run.cfg.agent.precision,
               "machine": machine_info(run.cfg.threads or None)}
    with open(run.run_dir / "segments.jsonl", "w" if fresh else "a") as f:  # a fresh run forgets the old one's
        f.write(json.dumps(segment) + "\n")


def offline_phase(run: Run, progress: bool) -> None:
    cfg = run.cfg
    t0, start = time.time(), run.step
    bar = tqdm(range(run.step + 1, cfg.steps + 1), initial=run.step, total=cfg.steps, desc="offline",
               disable=not progress, dynamic_ncols=True)
    for step in bar:
        run.step = step
        info = run.update(run.replay.sample(cfg.batch_size, run.sample_gen))
        if step % cfg.log_interval == 0 or step == cfg.steps:
            row = run.log(info, "offline", {"time/steps_per_s": (step - start) / max(time.time() - t0, 1e-9)})
            bar.set_postfix(critic=f"{row['critic/loss']:.3f}", q=f"{row['critic/q_mean']:.1f}",
                            succ=run.last_eval.get("success", float("nan")))
        if cfg.eval_episodes > 0 and (step % cfg.eval_interval == 0 or step == cfg.steps):
            run.evaluate("offline")
        if step % cfg.save_interval == 0 or step == cfg.steps:
            run.save("offline")
        if cfg.snapshot_interval and (step % cfg.snapshot_interval == 0 or step == cfg.steps):  # the offline end too
            run.snapshot()


def _open_loop(env, policy, obs) -> Iterator[tuple[np.ndarray, Step]]:
    """Endless (observation, step) pairs: each chunk decided at the current observation and stepped
    open-loop (trainer/rollout.py, unclipped as in evaluation). An ended episode drops the rest of its
    chunk and resets the env unseeded (its own RNG goes on); the policy's noise stream goes on too."""
    while True:
        for step in chunk_steps(env, policy.decide(obs).chunk):
            yield obs, step
            obs = step.obs
        if step.done:
            obs, _ = env.reset()


def _updates_at(env_step: int, warmup: int, utd: float) -> int:
    """Gradient updates after env step `env_step`: floor((t - warmup) * utd) in all by step t, so a
    fractional UTD (0.25: one update every 4 env steps) spreads evenly and survives `--resume`."""
    done = lambda t: int(max(t - warmup, 0) * utd + 1e-9)
    return done(env_step) - done(env_step - 1)


def _online_batch(run: Run) -> dict[str, torch.Tensor]:
    """Uniform over offline + online (QAM), or a fixed `online_share` from the online rows (RLPD)."""
    cfg = run.cfg
    if cfg.online_share is None or run.replay.size - run.offline_size < cfg.agent.horizon:
        return run.replay.sample(cfg.batch_size, run.sample_gen)
    return run.replay.sample_split(cfg.batch_size, run.offline_size, cfg.online_share, run.sample_gen)


def online_phase(run: Run, progress: bool) -> None:
    """QAM's online loop: one env step per iteration, chunks open-loop, UTD updates after the warm-up,
    online transitions appended to the offline data and sampled uniformly from the union (or, with
    `online_share`, a fixed fraction of every batch from the online transitions)."""
    cfg = run.cfg
    if cfg.online_delta is not None:
        run.agent.set_delta(cfg.online_delta)  # the paper's delta_online (App. hparams, `ag`)
    env, sparse = make_env(cfg.env), parse_env_name(cfg.env).sparse
    policy = Policy(run.agent, {"env": cfg.env}, device=run.device)
    # A resumed run starts a fresh episode, seeded off the evaluation seeds (ONLINE_SEED_OFFSET).
    episode_seed = cfg.seed * 100_000 + ONLINE_SEED_OFFSET + run.env_steps
    obs, _ = env.reset(seed=episode_seed)
    policy.reset(episode_seed)
    t0, start = time.time(), run.env_steps
    bar = tqdm(range(run.env_steps + 1, cfg.online_steps + 1), initial=run.env_steps, total=cfg.online_steps,
               desc="online", unit="env step", disable=not progress, dynamic_ncols=True)
    info: dict = {}
    # zip takes the bar's next step first, so the env is never stepped past cfg.online_steps.
    for env_step, (obs, step) in zip(bar, _open_loop(env, policy, obs)):  # noqa: B020 - the first obs seeds the loop
        run.env_steps = env_step
        reward = -float(step.reward != 0) if sparse else step.reward
        run.replay.add({"observations": obs, "actions": step.action, "rewards": reward,
                        "masks": 1.0 - step.terminated, "terminals": float(step.done), "next_observations": step.obs})
        for _ in range(_updates_at(env_step, cfg.online_warmup, cfg.utd)):
            run.step += 1
            info = run.update(_online_batch(run))
        if info and (env_step % cfg.log_interval == 0 or env_step == cfg.online_steps):
            rate = (env_step - start) / max(time.time() - t0, 1e-9)
            run.log(info, "online", {"time/env_steps_per_s": rate})
            bar.set_postfix(env_steps_s=f"{rate:.0f}", succ=run.last_eval.get("success", float("nan")))
        if cfg.eval_episodes > 0 and (env_step % cfg.eval_interval == 0 or env_step == cfg.online_steps):
            run.evaluate("online")
        if env_step % cfg.save_interval == 0 or env_step == cfg.online_steps:
            run.save("online")
        if cfg.snapshot_interval and env_step % cfg.snapshot_interval == 0:
            run.snapshot()


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True,
          data_source: Callable[[TrainConfig], TrainingData] = dataset_training_data) -> dict:
    """Offline, then (`online_steps`) online. `data_source(cfg)`: what to learn from (called once the
    seeds and threads are set, before the run directory exists); default the task's dataset."""
    run = _setup(cfg, resume, data_source)
    try:
        return _train(run, progress)
    finally:
        run.lock.close()


def _train(run: Run, progress: bool) -> dict:
    cfg, t0 = run.cfg, time.time()
    if run.env_steps == 0 and run.step < cfg.steps:
        offline_phase(run, progress)
    offline_eval = dict(run.last_eval)
    if cfg.online_steps > run.env_steps:
        online_phase(run, progress)
    if run.tb:
        run.tb.close()
    summary = {"env": cfg.env, "method": cfg.agent.method, "steps": run.step, "env_steps": run.env_steps,
               "run_dir": str(run.run_dir), "checkpoint": str(run.run_dir / "checkpoint"),
               "wall_time_s": time.time() - t0, "train_seconds": run.train_seconds,
               "offline_eval": offline_eval, "final_eval": run.last_eval}
    (run.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


@torch.no_grad()
def _val_critic_loss(agent: ActorCritic, val_sampler: ChunkSampler, batch_size: int) -> float:
    """The training critic loss on a held-out batch (FQL's trick: same loss function, val data)."""
    batch = val_sampler.sample(batch_size)
    with compute_precision(agent.cfg.precision, batch["observations"].device):
        loss, _ = agent.critic_loss(batch)
    return float(loss)
