"""Is the critic good enough to select? At start states, K behavior-flow proposals are ranked by the critic
and by the return that really follows each in the simulator.

    preflow diagnose                                           # the embedded policy, 20 states x 8 proposals
    preflow diagnose --checkpoint runs/cs1 --all-snapshots     # every runs/cs1/snapshots/step_* + checkpoint
    preflow diagnose --checkpoint cube-single-task1 --states 5 --num-proposals 4 --horizon-steps 50 --json d.json

Start states. The policy (its own K and delta unless --policy-proposals / --delta) plays seeded episodes
exactly as `preflow eval --seed S` does (episode i: env seed S + i, noise seed S + i; default S = 10000, the
validation seeds); every --every-th decision of an episode (0, every, 2 every, ...) is a start state, until
--states are collected or --episodes are played. Diagnosing never touches that env or that noise stream.

At a start state. K proposals are drawn by the agent's own action generation (`agent.act`: the behavior flow
for PReFlow, with a generator seeded by (seed, state index)), with the Q the selection ranks them by (the
critic ensemble's mean, `ActorCritic.choose`); the pessimistic value mean - rho std is reported beside it.
Each proposal's chunk (the proposal itself, unrefined: that is what Q scored) is stepped with
`chunk_steps` in its own copy of the env, then the policy itself continues (greedy, its own K and
selection) for --horizon-steps more env steps or to the episode's end. Its noise is reset to the same
seed for every proposal of a state, so returns differ by the chunk, not by the continuation's noise.

The return matches the critic's target (trainer/agents/base.py `critic_loss`, trainer/data/dataset.py
`chunks_at`): Q(s, a_{0:h}) ~ sum_{i<h} gamma^i r_i + gamma^h V(s_h), so G = sum_t gamma^t r_t over env steps
t from the start state, gamma = agent.cfg.discount. Rewards are the ones the critic was trained on: the
env's own single-task reward, which is what ogbench's `relabel_dataset` writes into the offline data
(successes - number of subtasks of the state before the step, as the env's 'pre' success timing computes
it), turned into -(r != 0) in sparse domains (trainer/data/dataset.py `_prepare`, trainer/train.py's
online phase). An episode that terminates (solved; mask 0) adds nothing after; one truncated by the time
limit, or a rollout cut at --horizon-steps, drops the tail gamma^T V(s_T) the critic would bootstrap:
proposals that have not solved the task by then tie at the same return (a state where all of them tie is
counted and left out of the ranking scores).

Env copies. `copy.deepcopy` of the whole env stack (TimeLimit's step count, CubeEnv's `_success` that the
next step's reward and termination read, the targets, MjData in full), sharing only what stepping never
changes: the MJCF description (dm_control cannot copy it) and the compiled MjModels (copying one costs
~70 ms; the geom colours post_step rewrites are drawing only). A qpos/qvel/act/ctrl/time restore plus
mj_forward is not enough: the next action's IK target reads site_xpos from the last substep's kinematics
and observations read cfrc_ext from mj_rnePostConstraint; observations then drift by ~1e-2 within 20
steps. The copies are exact bit for bit (tests/test_diagnose.py).

Metrics per state (K proposals): Spearman rank correlation of Q with G (states whose G are all tied are
skipped and counted), top-1 (the critic's argmax is among the proposals with the best G), regret
(best G - G of the pick). Aggregates: mean Spearman, top-1 rate (over the untied states: at a tied state
any pick is best), mean regret and mean G of the critic's pick, a uniform random pick (the mean over
proposals, its exact expectation) and the best: `gain_available` = best - random is what selection could
add, `gain_realized` = pick - random what the critic adds.
"""
from __future__ import annotations

import copy
import csv
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.stats import rankdata
from tqdm import tqdm

from trainer.agents.base import pessimistic_value
from trainer.checkpoint import resolve_checkpoint, run_checkpoints
from trainer.device import add_device_argument
from trainer.envs import make_env, parse_env_name
from trainer.errors import ConfigError
from trainer.policy import EMBEDDED_POLICY, Policy
from trainer.precision import compute_precision, fastest_kernels
from trainer.rollout import chunk_steps

TIE_TOL = 1e-9  # returns this close are the same outcome (the same reward sequence)


# ---- env copies ----
def _constant(value) -> bool:
    import mujoco
    from dm_control import mjcf

    if isinstance(value, (mujoco.MjModel, mjcf.Element)):
        return True
    return isinstance(value, (list, tuple)) and len(value) > 0 and all(_constant(v) for v in value)


def _shared(env) -> dict:
    """deepcopy memo {id: object} for what copies share: MJCF elements and MjModels held by the unwrapped
    env or by its attributes (the IK controller keeps its own model)."""
    u = env.unwrapped
    holders = [u, *(v for v in vars(u).values() if hasattr(v, "__dict__"))]
    return {id(v): v for h in holders for v in vars(h).values() if _constant(v)}


def copy_env(env):
    """An independent env in exactly `env`'s state; stepping either leaves the other as it was."""
    try:
        return copy.deepcopy(env, _shared(env))
    except (NotImplementedError, TypeError) as e:  # an env holding something copy cannot copy
        raise ConfigError(f"preflow diagnose cannot copy a {type(env.unwrapped).__name__} env's state: {e}") from e


# ---- returns ----
def reward_fn(env_name: str):
    """The env reward as the critic saw it in training (module docstring)."""
    if parse_env_name(env_name).sparse:
        return lambda r: -float(r != 0)
    return float


def rollout_return(env, chunk: np.ndarray, policy: Policy, noise_seed: int, extra_steps: int, discount: float,
                   reward) -> float:
    """sum_t gamma^t r_t: `chunk`, then `policy` for `extra_steps` env steps or to the episode's end."""
    policy.reset(noise_seed)
    rewards: list[float] = []
    limit = len(chunk) + extra_steps
    while True:
        for step in chunk_steps(env, chunk[:limit - len(rewards)]):
            rewards.append(reward(step.reward))
        if step.done or len(rewards) >= limit:
            return float(np.dot(discount ** np.arange(len(rewards)), rewards))
        chunk = policy.decide(step.obs).chunk


# ---- metrics ----
def _ranks(x: np.ndarray) -> np.ndarray:
    return rankdata(x)  # average ranks for ties: Spearman's rho is Pearson's r of these


def spearman(q: np.ndarray, g: np.ndarray) -> float:
    """Rank correlation across proposals; NaN when either side is all tied (no ranking to agree with)."""
    if np.ptp(g) <= TIE_TOL or np.ptp(q) == 0:
        return float("nan")
    return float(np.corrcoef(_ranks(q), _ranks(g))[0, 1])


def state_metrics(q: np.ndarray, g: np.ndarray) -> dict:
    pick, best = int(np.argmax(q)), float(g.max())
    return {"spearman": spearman(q, g), "tied": bool(np.ptp(g) <= TIE_TOL),
            "top1": bool(g[pick] >= best - TIE_TOL), "regret": best - float(g[pick]),
            "return_pick": float(g[pick]), "return_random": float(g.mean()), "return_best": best}


def _se(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def aggregate(per_state: list[dict]) -> dict:
    """Means over states; Spearman and top-1 over the states whose returns are not all tied."""
    if not per_state:
        return {"states": 0}
    col = {k: np.array([s[k] for s in per_state], dtype=float) for k in
           ("spearman", "spearman_pessimistic", "top1", "regret", "return_pick", "return_random", "return_best",
            "tied")}
    untied = col["tied"] == 0
    mean = lambda x: float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")  # noqa: E731
    out = {"states": len(per_state), "tied_states": int((~untied).sum()),
           **{k: mean(col[k][untied]) for k in ("spearman", "spearman_pessimistic", "top1")},
           # standard errors over states, to tell a change across snapshots from the noise of a few states
           **{f"{k}_se": _se(col[k][untied]) for k in ("spearman", "top1")},
           **{k: mean(col[k]) for k in ("regret", "return_pick", "return_random", "return_best")}}
    out["gain_available"] = out["return_best"] - out["return_random"]
    out["gain_realized"] = out["return_pick"] - out["return_random"]
    return out


# ---- start states and proposals ----
@dataclass
class StartState:
    episode: int
    decision: int
    env_step: int
    obs: np.ndarray


def start_states(env, policy: Policy, episodes: int, seed: int, every: int) -> Iterator[StartState]:
    """Seeded episodes played as `preflow eval` plays them, yielding every `every`-th decision's state
    while `env` is in it (the caller copies it before asking for the next)."""
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        policy.reset(seed + i)
        decision, env_step, step = 0, 0, None
        while step is None or not step.done:
            if decision % every == 0:
                yield StartState(i, decision, env_step, obs)
            for step in chunk_steps(env, policy.decide(obs).chunk):
                env_step, obs = env_step + 1, step.obs
            decision += 1


def _seed(*key: int) -> int:
    return int(np.random.SeedSequence([abs(k) for k in key]).generate_state(1)[0])


@torch.inference_mode()
def score_proposals(policy: Policy, obs: np.ndarray, num_proposals: int, seed: int):
    """(K, h, A) proposals drawn as the policy draws them, their Q (the ensemble mean the selection ranks
    by) and pessimistic value, in one batched call."""
    agent = policy.agent
    o = torch.from_numpy(np.asarray(obs, dtype=np.float32)).to(policy.device).unsqueeze(0)
    gen = torch.Generator().manual_seed(seed)  # a policy's streams live on the CPU (trainer/policy.py)
    with fastest_kernels(policy.precision, policy.device), compute_precision(policy.precision, policy.device):
        d = agent.act(o, num_proposals, "argmax", gen)
        flat = d.proposals[0]
        q_ens = agent.critic(o.expand(num_proposals, -1), flat)                      # (M, K)
    proposals = flat.view(num_proposals, policy.horizon, policy.action_dim).float().cpu().numpy()
    return (proposals, d.q_values[0].float().cpu().numpy(),
            pessimistic_value(q_ens.float(), agent.cfg.rho).cpu().numpy())


# ---- one checkpoint ----
def diagnose(policy: Policy, env_name: str | None = None, states: int = 20, episodes: int = 20, every: int = 10,
             seed: int = 10_000, num_proposals: int = 8, horizon_steps: int = 100, progress: bool = True) -> dict:
    if num_proposals < 2:
        raise ConfigError(f"--num-proposals must be at least 2 to rank proposals (got {num_proposals})")
    if min(states, episodes, every) < 1 or horizon_steps < 0:
        raise ConfigError("--states, --episodes and --every must be positive and --horizon-steps non-negative")
    env_name, t0 = env_name or policy.env, time.time()
    env, reward, discount = make_env(env_name), reward_fn(env_name), policy.agent.cfg.discount
    # The continuation has its own noise stream, so the start-state episodes stay those of `preflow eval`.
    cont = Policy(policy.agent, policy.config, policy.device, policy.num_proposals, policy.selection,
                  precision=policy.precision)
    per_state = []
    bar = tqdm(total=states * num_proposals, desc=f"diagnose step {policy.config.get('step', '?')}",
               unit="rollout", disable=not progress, leave=False)
    for j, s in zip(range(states), start_states(env, policy, episodes, seed, every)):
        proposals, q, q_pess = score_proposals(policy, s.obs, num_proposals, _seed(seed, j, 0))
        g = []
        for p in proposals:
            g.append(rollout_return(copy_env(env), p, cont, _seed(seed, j, 1), horizon_steps, discount, reward))
            bar.update()
        g = np.array(g)
        per_state.append({"episode": s.episode, "decision": s.decision, "env_step": s.env_step,
                          **state_metrics(q, g), "spearman_pessimistic": spearman(q_pess, g),
                          "q": q.tolist(), "q_pessimistic": q_pess.tolist(), "returns": g.tolist()})
    bar.close()
    return {"env": env_name, "step": policy.config.get("step"), "num_proposals": num_proposals,
            "policy_num_proposals": policy.num_proposals, "delta": float(getattr(policy.agent, "delta", 0.0)),
            "horizon_steps": horizon_steps, "discount": discount, "seed": seed, "every": every,
            **aggregate(per_state), "wall_s": time.time() - t0, "per_state": per_state}


CSV_FIELDS = ("step", "spearman", "spearman_se", "spearman_pessimistic", "top1", "top1_se", "regret", "return_pick",
              "return_random", "return_best", "gain_available", "gain_realized", "states", "tied_states", "wall_s",
              "checkpoint")


def write_curve(rows: list[dict], out: Path) -> tuple[Path, Path]:
    """diagnose.csv (one row per checkpoint) and diagnose.png (Spearman and top-1 against the step)."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    with open(out / "diagnose.csv", "w", newline="") as f:
        w = csv.DictWriter(f, CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    steps = [r["step"] for r in rows]
    for key, marker, label in (("spearman", "o-", "Spearman(Q, return)"), ("top1", "s-", "top-1 agreement")):
        ax.errorbar(steps, [r[key] for r in rows], yerr=[r[f"{key}_se"] for r in rows], fmt=marker, capsize=3,
                    label=f"{label} ± s.e.")
    ax.axhline(0, color="k", lw=0.6)
    ax.set(xlabel="training step", ylim=(-1.05, 1.05), title=f"critic vs simulator, K={rows[0]['num_proposals']}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "diagnose.png", dpi=100)
    plt.close(fig)
    return out / "diagnose.csv", out / "diagnose.png"


# ---- command line ----
def add_arguments(p) -> None:
    p.add_argument("--checkpoint", default=None, help="a shipped policy's name, a checkpoint directory or a run "
                                                      "directory (default: the embedded policy)")
    p.add_argument("--all-snapshots", action="store_true", help="every RUN/snapshots/step_* and RUN/checkpoint: "
                                                                "writes diagnose.csv and diagnose.png into --out")
    p.add_argument("--out", default=None, help="folder for the CSV and plot (default RUN/diagnose)")
    p.add_argument("--env", default=None, help="env (default: the checkpoint's own task)")
    p.add_argument("--states", type=int, default=20, help="start states")
    p.add_argument("--episodes", type=int, default=20, help="at most this many seeded episodes to take them from")
    p.add_argument("--every", type=int, default=10, help="a start state every this many decisions of an episode")
    p.add_argument("--seed", type=int, default=10_000, help="first episode seed (default: the validation seeds)")
    p.add_argument("--num-proposals", "-K", type=int, default=8, help="proposals ranked at each start state")
    p.add_argument("--horizon-steps", type=int, default=100, help="env steps the policy plays after the chunk")
    p.add_argument("--policy-proposals", type=int, default=None, help="the playing policy's K (default: its own)")
    p.add_argument("--delta", type=float, default=None, help="the playing policy's refinement scale")
    add_device_argument(p)
    p.add_argument("--no-progress", action="store_true")


def _summary(r: dict) -> str:
    return (f"step {r['step']}: Spearman {r['spearman']:+.3f}±{r['spearman_se']:.3f} (pessimistic "
            f"{r['spearman_pessimistic']:+.3f}), top-1 {r['top1']:.2f}±{r['top1_se']:.2f}, regret {r['regret']:.2f} "
            f"over {r['states']} states ({r['tied_states']} tied); "
            f"return pick {r['return_pick']:.2f} / random {r['return_random']:.2f} / best {r['return_best']:.2f}; "
            f"{r['wall_s']:.0f} s")


def run(args) -> dict:
    paths = run_checkpoints(args.checkpoint or str(EMBEDDED_POLICY), args.all_snapshots)
    results = []
    for path in paths:
        policy = Policy.load(path, args.device, num_proposals=args.policy_proposals, delta=args.delta)
        r = diagnose(policy, args.env, args.states, args.episodes, args.every, args.seed, args.num_proposals,
                     args.horizon_steps, progress=not args.no_progress)
        results.append({"checkpoint": str(path), **r})
        print(_summary(r))
    if not args.all_snapshots:
        return results[0]
    out = Path(args.out) if args.out else resolve_checkpoint(args.checkpoint) / "diagnose"
    csv_path, png = write_curve(results, out)
    print(f"wrote {csv_path} and {png}")
    return {"csv": str(csv_path), "plot": str(png), "checkpoints": results}
