"""Is PReFlow's refinement timid, noisy or wrong? One checkpoint probed three ways, cheapest first.

    preflow refine-probe --checkpoint RUN/snapshots/step_0050000 \
        --dataset-path data/cube-double-1000/cube-double-play-v0.npz \
        --metrics RUN/metrics.csv --match-move FEDIT_RUN/checkpoint --eta 0.01,0.03 --action-noise 0,0.5 \
        --episodes 100 --seed 10000 --out docs/results/cube-double/refine-probe

1. **Training trace** (`--metrics`, the run's metrics.csv): tau, the refinement's dispersion E||y1||^2 / d and
   |grad_a Q| over training, and the mean shift the tilt asks for in action space, tau * delta^2 * |grad_a Q|.
2. **The learned mean against the tilt's** at held-out validation states (the -val.npz beside the dataset), one
   behavior proposal a per state: the target of eq. vtgt is the tilted density N(0, I) exp(tau Q(s, a + delta y))
   (Alg. PReFlow), whose mean to first order in delta is m* = tau * delta * grad_a Q(s, a) (target critic, as the
   refinement trains). The refiner's mean m = E[y1 | s, a] is estimated from `--samples` draws. Reported: |m|, |m*|,
   their cosine, |m| / |m*|, the residual noise per dimension std(y1), and the critic's gain from a -> a + delta m
   (the directed move) and from the refined chunk as it acts (with noise). With `--match-move` a FEdit checkpoint's
   own move |a_edit - a| at the same states is measured for scale.
3. **Acting** (K = 1, `--episodes` seeded episodes, validation seeds by default): the behavior flow alone; the
   refinement as trained; the refinement with its noise y0 scaled by each `--action-noise` (0: the noise-free path);
   and a + eta * grad_a Q (online critic mean, clipped) for each `--eta`, plus the eta whose mean move equals the
   FEdit checkpoint's (`--match-move`); and a + s * sign(grad_a Q) for each `--sign-step` s, the steepest move in
   a box of half-width s per entry, where FEdit's tanh-bounded edit lives. Is the critic good enough to act on, is
   the noise what costs, and does FEdit's edit act like a box-bounded step along the critic's gradient?

A FEdit checkpoint is probed the same way from its side: its edit's move and its critic's gain at the states, and
the acting rows with the edit in place of the refinement (delta = its edit scale; `--action-noise` scales the
editor's noise; a + eta grad_a Q with its own critic), which tells a critic good enough to act on from an editor
that finds more than the critic's local gradient.

Every acting row plays the same seeded episodes (trainer/evaluation.py), so rows are paired.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import torch

from trainer.agents.base import ChunkDecision, standard_normal
from trainer.data.dataset import dataset_paths
from trainer.device import CPU, Compute, add_device_argument
from trainer.envs import parse_env_name
from trainer.errors import ConfigError
from trainer.evaluation import evaluate
from trainer.intervals import paired_difference
from trainer.policy import Policy
from trainer.studies.markdown import table
from trainer.studies.q_gain import states_from

BLOCK = 256  # states per batched forward in the mean-field probe


# ---- 1. training trace ----
def training_trace(metrics_csv: Path, every: int, delta: float) -> list[dict]:
    with open(metrics_csv) as f:
        rows = [r for r in csv.DictReader(f) if r.get("refine/tau")]
    if not rows:
        raise ConfigError(f"{metrics_csv} has no refine/tau column: not a PReFlow run's metrics.csv")
    out = []
    for r in rows:
        step = int(float(r["step"]))
        if step % every and r is not rows[-1]:
            continue
        tau, grad = float(r["refine/tau"]), float(r["refine/grad_q_norm"])
        out.append({"step": step, "phase": r["phase"], "tau": tau, "dispersion": float(r["refine/dispersion"]),
                    "grad_q_norm": grad, "tilt_shift": tau * delta ** 2 * grad})
    return out


# ---- 2. the learned mean against the tilt's ----
@torch.no_grad()
def mean_field(policy: Policy, obs: np.ndarray, samples: int, seed: int) -> dict[str, np.ndarray]:
    agent = policy.agent
    if agent.method == "editor":
        return edit_field(policy, obs, seed)
    if agent.method != "preflow":
        raise ConfigError(f"refine-probe needs a PReFlow or FEdit checkpoint, got method {agent.method!r}")
    gen = torch.Generator().manual_seed(seed)  # on the CPU: the same draws on every device
    delta, tau, D = float(agent.delta), float(agent.tau), agent.chunk_dim
    rows = {k: [] for k in ("m_norm", "target_norm", "cosine", "ratio", "noise_std", "gain_directed",
                            "gain_target", "gain_acting", "move_acting", "grad_norm")}
    for start in range(0, len(obs), BLOCK):
        o = torch.from_numpy(obs[start:start + BLOCK]).to(policy.device)
        B = len(o)
        a = agent.propose(o, standard_normal(B, (D,), gen, o.device))
        y1 = agent.refiner.sample(o.repeat_interleave(samples, 0), a.repeat_interleave(samples, 0),
                                  standard_normal(B * samples, (D,), gen, o.device)).view(B, samples, D)
        m = y1.mean(1)
        grad = agent.target_q_gradient(o, a)
        target = tau * delta * grad                                   # first-order mean of the tilt (eq. vtgt)
        q = agent.q_mean
        q_a = q(o, a)
        acting = agent.clip(a + delta * y1[:, 0])
        rows["m_norm"].append(m.norm(dim=-1))
        rows["target_norm"].append(target.norm(dim=-1))
        rows["cosine"].append(torch.nn.functional.cosine_similarity(m, target, dim=-1))
        rows["ratio"].append(m.norm(dim=-1) / target.norm(dim=-1).clamp_min(1e-8))
        rows["noise_std"].append((y1 - m[:, None]).std(1).mean(-1))
        rows["gain_directed"].append(q(o, agent.clip(a + delta * m)) - q_a)
        rows["gain_target"].append(q(o, agent.clip(a + delta * target)) - q_a)
        rows["gain_acting"].append(q(o, acting) - q_a)
        rows["move_acting"].append((acting - a).norm(dim=-1))
        rows["grad_norm"].append(agent.q_gradient(agent.critic, o, a).norm(dim=-1))
    return {k: torch.cat(v).cpu().numpy() for k, v in rows.items()}


@torch.no_grad()
def edit_field(policy: Policy, obs: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """FEdit's side of the same probe: how far its edit moves a behavior proposal as it acts (K = 1), what its own
    critic gains by it, and that critic's gradient norm at the proposal (which a + eta grad Q acts on)."""
    agent = policy.agent
    gen = torch.Generator().manual_seed(seed)
    rows = {k: [] for k in ("gain_acting", "move_acting", "grad_norm")}
    for start in range(0, len(obs), BLOCK):
        o = torch.from_numpy(obs[start:start + BLOCK]).to(policy.device)
        d = agent.act(o, num_proposals=1, generator=gen)
        a = d.proposals[:, 0]
        rows["gain_acting"].append(agent.q_mean(o, d.action) - agent.q_mean(o, a))
        rows["move_acting"].append((d.action - a).norm(dim=-1))
        rows["grad_norm"].append(agent.q_gradient(agent.critic, o, a).norm(dim=-1))
    return {k: torch.cat(v).cpu().numpy() for k, v in rows.items()}


@torch.no_grad()
def edit_move(policy: Policy, obs: np.ndarray, seed: int) -> float:
    """A FEdit checkpoint's mean move |a_edit - a| at these states, as it acts (K = 1)."""
    if policy.agent.method != "editor":
        raise ConfigError(f"--match-move needs a FEdit (editor) checkpoint, got method {policy.agent.method!r}")
    return float(edit_field(policy, obs, seed)["move_acting"].mean())


# ---- 3. acting ----
class GradientStep:
    """Acts with the behavior flow's proposal moved eta along the online critic's gradient, a + eta grad_a Q,
    clipped: FEdit's direction of travel without its learned editor. With `sign` the move is eta sign(grad_a Q),
    the steepest step in a box of half-width eta per entry, the set FEdit's bounded edit lives in (tanh * edit
    scale). Everything else is the wrapped agent's."""

    def __init__(self, agent, eta: float, sign: bool = False):
        self.agent, self.eta, self.sign = agent, eta, sign

    def __getattr__(self, name):
        return getattr(self.agent, name)

    @torch.no_grad()
    def act(self, obs, num_proposals=None, selection=None, generator=None, with_q=True) -> ChunkDecision:
        agent = self.agent
        proposals, q, selected, a = agent.choose(agent.propose, obs, num_proposals, selection, generator, with_q)
        gradient = agent.q_gradient(agent.critic, obs, a)
        step = self.eta * (gradient.sign() if self.sign else gradient)
        return ChunkDecision(agent.clip(a + step), proposals, q, selected, step)


class GradientStepPolicy(Policy):
    """`Policy` over `GradientStep`; decides outside inference mode, since grad_a Q needs autograd."""

    def __init__(self, base: Policy, eta: float, sign: bool = False):
        super().__init__(GradientStep(base.agent, eta, sign), base.config, base.device, num_proposals=1)

    def decide(self, obs, committed=None, guidance: float = 0.0):
        with torch.no_grad():   # q_gradient enables autograd for its own step
            return self._decide(obs, None, 0.0)


def acting_rows(base: Policy, etas: list[float], noises: list[float], episodes: int, seed: int,
                progress: bool, batch: int = 1, sign_steps: list[float] = ()) -> list[dict]:
    delta, noise0, what = base.delta, base.agent.action_noise, base.agent.delta_bounds  # refinement | edit
    variants = [("behavior flow alone", dict(delta=0.0)), (f"{what} as trained", dict(delta=delta))]
    variants += [(f"{what}, noise x{s:g}", dict(delta=delta, action_noise=s)) for s in noises]
    variants += [(f"a + {eta:.4g} grad Q", dict(eta=eta)) for eta in etas]
    variants += [(f"a + {eta:.4g} sign(grad Q)", dict(eta=eta, sign=True)) for eta in sign_steps]
    rows = []
    for label, v in variants:
        if "eta" in v:
            policy = GradientStepPolicy(base, v["eta"], v.get("sign", False))
        else:
            policy = Policy(base.agent, base.config, base.device, num_proposals=1, delta=v["delta"],
                            action_noise=v.get("action_noise", noise0))
        r = evaluate(policy, episodes=episodes, seed=seed, progress=progress, batch=1 if "eta" in v else batch)
        rows.append({"variant": label, **v, "success": r.success_rate, "ci95": list(r.success_ci95),
                     "mean_length": r.mean_episode_length, "successes": r.successes})
        print(f"{label}: {r.success_rate:.2f}", flush=True)
    base.agent.set_delta(delta)
    base.agent.set_action_noise(noise0)
    reference = rows[1]["successes"]
    for r in rows:
        r["vs_trained"] = dict(zip(("mean", "low", "high"), paired_difference(r["successes"], reference)))
    return rows


def _stat(x: np.ndarray) -> dict:
    return {"mean": float(np.mean(x)), "se": float(np.std(x, ddof=1) / math.sqrt(len(x)))}


def markdown(result: dict) -> str:
    tau = f"tau {result['tau']:.3g}, " if result.get("tau") is not None else ""
    lines = [f"`preflow refine-probe` on {result['checkpoint']} ({result['method']}, step {result['step']:,}; {tau}"
             f"delta {result['delta']:g})", ""]
    if result.get("trace"):
        lines += ["**Training trace** (metrics.csv): tilt shift = tau delta^2 |grad_a Q|, the mean move in action "
                  "space the tilt asks for; the noise's is delta sqrt(d) sqrt(dispersion).", "",
                  *table(["step", "phase", "tau", "dispersion", "\\|grad_a Q\\|", "tilt shift"],
                         ([f"{r['step']:,}", r["phase"], f"{r['tau']:.2f}", f"{r['dispersion']:.2f}",
                           f"{r['grad_q_norm']:.2f}", f"{r['tilt_shift']:.3f}"] for r in result["trace"])), ""]
    mf = result["mean_field"]
    title = ("**Learned mean against the tilt's**" if result["method"] == "preflow" else "**The edit as it acts**")
    each = f", {result['samples']} refinement samples each" if result["method"] == "preflow" else ", one chunk each"
    lines.append(f"{title} at {result['states']} validation states{each} (mean ± standard error over states):")
    names = {"m_norm": "\\|E[y1 \\| s, a]\\| (learned)", "target_norm": "\\|tau delta grad Q\\| (the tilt's mean)",
             "cosine": "cosine(learned, tilt)", "ratio": "\\|learned\\| / \\|tilt\\|",
             "noise_std": "std of y1 per dimension", "grad_norm": "\\|grad_a Q\\| (online critic)",
             "gain_directed": "Q(a + delta E[y1]) - Q(a)", "gain_target": "Q(a + delta tau delta grad Q) - Q(a)",
             "gain_acting": "Q(chunk as it acts) - Q(a)", "move_acting": "\\|chunk as it acts - a\\|"}
    quantities = [[names[k], f"{v['mean']:.3f} ± {v['se']:.3f}"] for k, v in mf.items()]
    if result.get("edit_move") is not None:
        quantities += [[f"\\|FEdit's edit\\| ({result['match_move']})", f"{result['edit_move']:.3f}"],
                       ["eta matching it, \\|edit\\| / \\|grad_a Q\\|", f"{result['matched_eta']:.4g}"]]
    lines += ["", *table(["quantity", "value"], quantities)]
    if result.get("acting"):
        lines += ["", f"**Acting**, K = 1, {result['episodes']} episodes from seed {result['seed']} (paired):", "",
                  *table(["variant", "success", "95% CI", "mean length",
                          f"− {result['acting'][1]['variant']} (paired)"],
                         ([r["variant"], f"{r['success']:.2f}", f"{r['ci95'][0]:.2f}–{r['ci95'][1]:.2f}",
                           f"{r['mean_length']:.0f}", f"{r['vs_trained']['mean']:+.2f} [{r['vs_trained']['low']:+.2f}, "
                           f"{r['vs_trained']['high']:+.2f}]"] for r in result["acting"]))]
    return "\n".join(lines) + "\n"


def refine_probe(checkpoint: str, dataset_path: str, metrics: str | None = None, match_move: str | None = None,
                 etas: tuple[float, ...] = (), noises: tuple[float, ...] = (), states: int = 1024, samples: int = 32,
                 episodes: int = 100, seed: int = 10000, every: int = 5000, out: Path | None = None,
                 progress: bool = True, compute: Compute = CPU, match_multiples: tuple[float, ...] = (1.0,),
                 sign_steps: tuple[float, ...] = ()) -> dict:
    if states < 2 or samples < 2:
        raise ConfigError(f"--states and --samples must be at least 2, got {states} and {samples}")
    torch.manual_seed(seed)
    base = Policy.load(checkpoint, compute.device)
    _, val = dataset_paths(parse_env_name(base.env), dataset_path, None)
    obs = states_from(val, states, seed)
    tau = float(base.agent.tau) if base.agent.method == "preflow" else None
    result = {"checkpoint": str(checkpoint), "method": base.agent.method, "step": int(base.config.get("step", 0)),
              "tau": tau, "delta": base.delta, "states": len(obs), "samples": samples, "episodes": episodes,
              "seed": seed}
    if metrics:
        result["trace"] = training_trace(Path(metrics), every, base.delta)
    result["mean_field"] = {k: _stat(v) for k, v in mean_field(base, obs, samples, seed).items()}
    etas = list(etas)
    if match_move:
        result["match_move"] = str(match_move)
        result["edit_move"] = edit_move(Policy.load(match_move, compute.device), obs, seed)
        result["matched_eta"] = result["edit_move"] / result["mean_field"]["grad_norm"]["mean"]
        etas += [round(m * result["matched_eta"], 4) for m in match_multiples]
    if episodes > 0:
        result["acting"] = acting_rows(base, etas, list(noises), episodes, seed, progress, compute.batch,
                                       list(sign_steps))
    text = markdown(result)
    print(text)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "refine_probe.md").write_text(text)
    return result


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(",") if v.strip())


def add_arguments(p) -> None:
    p.add_argument("--checkpoint", required=True, help="a PReFlow checkpoint or snapshot directory")
    p.add_argument("--dataset-path", required=True, help="the training .npz; its -val.npz gives the states")
    p.add_argument("--metrics", help="the run's metrics.csv, for the training trace")
    p.add_argument("--every", type=int, default=5000, help="trace one row every this many steps")
    p.add_argument("--match-move", metavar="FEDIT_CHECKPOINT",
                   help="a FEdit checkpoint: measure its edit's size and act with the eta that matches it")
    p.add_argument("--match-multiples", type=_floats, default=(1.0,),
                   help="with --match-move: act with these multiples of the matching eta (default 1)")
    p.add_argument("--eta", type=_floats, default=(), help="comma-separated step sizes for a + eta grad_a Q")
    p.add_argument("--sign-step", type=_floats, default=(),
                   help="comma-separated per-entry sizes s for a + s sign(grad_a Q): the steepest step in FEdit's box")
    p.add_argument("--action-noise", type=_floats, default=(), help="comma-separated scales of y0 when acting")
    p.add_argument("--states", type=int, default=1024, help="validation states for the mean-field probe")
    p.add_argument("--samples", type=int, default=32, help="refinement samples per state")
    p.add_argument("--episodes", type=int, default=100, help="episodes per acting row (0: no acting)")
    p.add_argument("--seed", type=int, default=10000, help="first episode seed (default: validation seeds)")
    add_device_argument(p, batch=True)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--out", help="write refine_probe.md here")


def run(args) -> dict:
    return refine_probe(args.checkpoint, args.dataset_path, args.metrics, args.match_move, args.eta,
                        args.action_noise, args.states, args.samples, args.episodes, args.seed, args.every,
                        Path(args.out) if args.out else None, not args.no_progress, Compute.from_args(args),
                        args.match_multiples, args.sign_step)
