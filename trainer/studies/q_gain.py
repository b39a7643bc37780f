"""How hard does each policy push on its own critic? At held-out dataset states, the chunk the policy acts
with is scored by its critic against chunks from its behavior flow, with no simulator.

    preflow q-gain runs/cube-double                    # every trial of a sweep, at the end of offline and online
    preflow q-gain runs/cs1 --states 256 --behavior-samples 16 --out /tmp/gain --json /tmp/gain.json

Every method here improves on the same behavior flow pi_beta with the same critic ensemble; they differ in how
the improvement is made: PReFlow picks the best of K proposals and refines it (Alg. preflow-action), QAM follows
the critic's action gradient through adjoint matching (its step scales with inv_temp * grad_a Q), FEdit edits the
proposal within a bounded Gaussian. So at each state s (drawn uniformly, seeded, from the validation file beside
the run's dataset: transitions no update saw) this measures, with the critic mean Q the policies themselves use:

- gain: Q(s, a_pi) - mean_m Q(s, a_beta^m), a_pi the policy's chunk (its own K, delta, editor), a_beta^m
  M behavior-flow chunks;
- spread: std_m Q(s, a_beta^m), how far apart the critic puts the behavior flow's own chunks; z = gain / spread,
  the gain in units of that spread (0: the policy is no better than a random behavior chunk);
- rank: the share of the M behavior chunks the policy's chunk beats (0.5: a random behavior chunk);
- grad: |grad_a Q(s, a_beta)|, the L2 norm over the chunk, what QAM's adjoint starts from (eq. lean-adjoint);
- target rank (QAM only): the rank a chunk drawn from QAM's own target, pi_beta(a | s) exp(inv_temp Q(s, a)), would
  have, estimated by self-normalised weights on the M behavior chunks. A trained fast flow that reaches its target
  ranks there; one far below it has not learned what the adjoint asks, one at it does what its temperature asks.

These are what each critic believes, not returns: a large gain on a wrong critic is exploitation, which
`preflow diagnose` (ranking against simulated returns) and the test success of `preflow compare` judge.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
import yaml

from trainer.agents.base import standard_normal
from trainer.data.dataset import dataset_paths
from trainer.device import add_device_argument
from trainer.envs import parse_env_name
from trainer.errors import ConfigError
from trainer.policy import Policy
from trainer.studies.compare import Trial, find_trials, offline_end, online_end
from trainer.studies.markdown import table

BLOCK = 128  # states per batched forward: M behavior chunks each, so BLOCK * M rows
METRICS = ("q_policy", "gain", "spread", "rank", "grad", "target_rank")  # per state; target_rank for QAM only


def validation_states(run: Path, states: int, seed: int, dataset_path: str | None = None) -> np.ndarray:
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    _, val = dataset_paths(parse_env_name(cfg["env"]), dataset_path or cfg.get("dataset_path"),
                           cfg.get("dataset_dir"))
    return states_from(val, states, seed)


def states_from(val: Path, states: int, seed: int) -> np.ndarray:
    """`states` observations of a validation .npz, drawn uniformly without replacement (seeded), in file order."""
    with np.load(val) as data:
        obs = data["observations"]
        idx = np.random.default_rng(seed).choice(len(obs), size=min(states, len(obs)), replace=False)
        return obs[np.sort(idx)].astype(np.float32)


def gain_per_state(policy: Policy, obs: np.ndarray, behavior_samples: int, seed: int) -> dict[str, np.ndarray]:
    """Per state: the policy's Q, its gain over the behavior chunks, their spread, the policy's rank among them,
    and the critic's action-gradient norm at the behavior chunks (averaged over them)."""
    agent, M = policy.agent, behavior_samples
    gen = torch.Generator().manual_seed(seed)  # on the CPU: the same draws on every device
    rows = {k: [] for k in METRICS}
    for start in range(0, len(obs), BLOCK):
        o = torch.from_numpy(obs[start:start + BLOCK]).to(policy.device)
        B = len(o)
        with torch.no_grad():
            chunk = agent.act(o, policy.num_proposals, policy.selection, gen).action
            o_rep = o.repeat_interleave(M, 0)
            behavior = agent.propose(o_rep, standard_normal(B * M, (agent.chunk_dim,), gen, o.device))
            q_pi, q_beta = agent.q_mean(o, chunk), agent.q_mean(o_rep, behavior).view(B, M)
        rows["q_policy"].append(q_pi)
        rows["gain"].append(q_pi - q_beta.mean(1))
        rows["spread"].append(q_beta.std(1, unbiased=False))
        rows["rank"].append((q_beta < q_pi[:, None]).float().mean(1))
        rows["grad"].append(agent.q_gradient(agent.critic, o_rep, behavior).norm(dim=-1).view(B, M).mean(1))
        if agent.method == "qam":
            rows["target_rank"].append(tilted_rank(q_beta, agent.cfg.qam_inv_temp))
    return {k: torch.cat(v).cpu().numpy() for k, v in rows.items() if v}


def tilted_rank(q: torch.Tensor, inv_temp: float) -> torch.Tensor:
    """E[rank] under weights softmax(inv_temp q) over M chunks (B, M); rank = share of the M chunks beaten."""
    ranks = (q[:, None, :] < q[:, :, None]).float().mean(-1)
    return (torch.softmax(inv_temp * q, dim=1) * ranks).sum(1)


def summarize(per_state: dict[str, np.ndarray]) -> dict:
    """Means with their standard errors over states; z over the states whose behavior chunks the critic
    does not tie (spread > 0)."""
    def stat(x):
        return {"mean": float(np.mean(x)), "se": float(np.std(x, ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0}

    spread = per_state["spread"]
    untied = spread > 1e-6
    out = {k: stat(per_state[k]) if k in per_state else None for k in METRICS}
    out["z"] = stat(per_state["gain"][untied] / spread[untied]) if untied.any() else None
    out["states"], out["tied_states"] = len(spread), int((~untied).sum())
    return out


def measure(trials: list[Trial], states: int, behavior_samples: int, seed: int,
            dataset_path: str | None = None, device: str = "cpu") -> list[dict]:
    rows = []
    for trial in trials:
        obs = None
        for end, path in (("offline", offline_end(trial)), ("online", online_end(trial))):
            if path is None:
                continue
            obs = validation_states(trial.path, states, seed, dataset_path) if obs is None else obs
            policy = Policy.load(path, device)
            summary = summarize(gain_per_state(policy, obs, behavior_samples, seed))
            step = int(policy.config.get("step", 0))
            rows.append({"run": str(trial.path), "method": trial.method, "seed": trial.seed, "end": end,
                         "step": step, "num_proposals": policy.num_proposals, **summary})
            print(f"{trial.name}, {end} end (step {step:,}): gain {summary['gain']['mean']:+.2f}, "
                  f"rank {summary['rank']['mean']:.2f}", flush=True)
    return rows


def _pm(s: dict | None, fmt: str = "+.2f") -> str:
    return "–" if s is None else f"{s['mean']:{fmt}} ± {s['se']:.2f}"


def markdown(rows: list[dict], states: int, behavior_samples: int, seed: int) -> str:
    lines = [f"{states} validation states (seed {seed}), each policy's chunk against {behavior_samples} chunks of "
             "its behavior flow, scored by its own critic mean; mean ± standard error over states.", "",
             *table(["trial", "end (step)", "Q(s, a_pi)", "gain over behavior", "spread of behavior Q", "z", "rank",
                     "\\|grad_a Q\\|", "target rank"],
                    ([f"{r['method']}, seed {r['seed']}", f"{r['end']} ({r['step']:,})", _pm(r["q_policy"], ".1f"),
                      _pm(r["gain"]), _pm(r["spread"], ".2f"), _pm(r["z"]), _pm(r["rank"], ".2f"),
                      _pm(r["grad"], ".2f"), _pm(r["target_rank"], ".2f")] for r in rows))]
    return "\n".join(lines) + "\n"


def q_gain(paths: list[Path], states: int = 1024, behavior_samples: int = 32, seed: int = 0,
           out: Path | None = None, dataset_path: str | None = None, device: str = "cpu") -> dict:
    if states < 2 or behavior_samples < 2:
        raise ConfigError(f"--states and --behavior-samples must be at least 2, got {states} and {behavior_samples}")
    torch.manual_seed(seed)
    rows = measure(find_trials(paths), states, behavior_samples, seed, dataset_path, device)
    if not rows:
        raise ConfigError("no trial has reached the end of offline yet: nothing to measure")
    text = markdown(rows, states, behavior_samples, seed)
    print(text)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "q_gain.md").write_text(text)
    return {"states": states, "behavior_samples": behavior_samples, "seed": seed, "rows": rows}


def add_arguments(p) -> None:
    p.add_argument("paths", nargs="+", help="a sweep directory (one run directory per trial) or run directories")
    p.add_argument("--states", type=int, default=1024, help="validation states, drawn uniformly")
    p.add_argument("--behavior-samples", type=int, default=32, help="behavior-flow chunks per state")
    p.add_argument("--seed", type=int, default=0, help="seeds the states and every draw")
    p.add_argument("--dataset-path", help="the training .npz whose -val.npz holds the states "
                                          "(default: each run's own dataset_path)")
    p.add_argument("--out", help="write q_gain.md here")
    add_device_argument(p)


def run(args) -> dict:
    return q_gain([Path(p).expanduser() for p in args.paths], args.states, args.behavior_samples, args.seed,
                  Path(args.out) if args.out else None, args.dataset_path, args.device)
