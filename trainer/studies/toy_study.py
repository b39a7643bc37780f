"""Why the toy's refinement flow loses two of the three modes: each hypothesis is one variant of its update.

    preflow toy-study                                  # every variant, seeds 0,1,2, 2000 steps, 2 processes
    preflow toy-study --variants paper,flow-weighted --seeds 0 --steps 500 --out runs/toy-study

The problem is `trainer/studies/toy.py`'s three-peak bandit. Every variant trains the same network as
`preflow toy --method flow` (FlowRefinement's velocity field: 3x256, zero output layer, 32 Euler steps,
Adam with the step schedule, clip 1.0) on the regression of eq. `vtgt` over the bridge of
eq. `reference-bridge` (eq. `actor-loss`), and changes one thing: where the endpoints y1 come from, how
the samples are weighted, how v is parameterised, the learning rate, or the tilt tau. The variant
`paper` is the update as the paper writes it (Alg. PReFlow) and reproduces `preflow toy --method flow`.

Writes into --out: `study.csv` (variant, seed, step, kl_euler, the fraction of samples near each mode),
`summary.json` (per variant: final fractions mean/sd over seeds, the largest gap to the target, KL), and
`modes.png` / `kl.png` (the curves per variant). docs/toy.md reads them.
"""
from __future__ import annotations

import csv
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from trainer.errors import ConfigError
from trainer.flows import euler_rollout, reference_bridge, reference_velocity, refinement_velocity_target
from trainer.networks import VelocityField
from trainer.studies.markdown import table
from trainer.studies.toy import (
    ACT_DIM,
    DELTA,
    PROPOSAL,
    TAU,
    critic,
    critic_grad,
    estimate_kl,
    eval_steps,
    gaussian_log_prob,
    lr_factor,
    mode_fractions,
    ode_sample_with_log_prob,
    sample_target,
    target_mode_fractions,
)

ENDPOINTS = ("flow", "flow-weighted", "reference-weighted", "target")


@dataclass(frozen=True)
class Variant:
    hypothesis: str
    source: str
    endpoints: str = "flow"           # one of ENDPOINTS (see `draw_endpoints`)
    buffer_batches: int = 1           # replay buffer of endpoints, in batches; 1 = the latest batch only
    regressions_per_batch: int = 1    # gradient steps per generated batch of endpoints
    time_weight: bool = False         # the AM weight 4/sigma_t^2 = 2t/(1-t) (eq. app-velocity-weight)
    around_reference: bool = False    # v = v_0 + net (starts at the reference velocity) instead of v = net
    lr: float = 5e-4
    warmup: int = 0                   # linear learning-rate warm-up steps
    tau: float = TAU
    exact_start: int = 0              # the first N steps regress on exact samples of q* (start at the target)
    weight_power: float = 1.0         # importance weights w^beta: beta < 1 trades the weights' bias for variance
    batch_size: int = 256


VARIANTS = {
    "paper": Variant("the update as written: on-policy ODE endpoints, unweighted regression, v = net",
                     "Alg. PReFlow, eq. vtgt, eq. actor-loss"),
    "replay": Variant("a replay buffer keeps early multi-modal endpoints in the regression (16 batches, "
                      "4 regressions per generated batch)", "Adjoint Sampling's replay buffer",
                      buffer_batches=16, regressions_per_batch=4),
    "time-weight": Variant("the omitted AM time weight 4/sigma_t^2 = 2t/(1-t) changes the finite-network fit",
                           "Adjoint Matching; omitted following RAM", time_weight=True),
    "around-reference": Variant("v = v_0 + net with a zero last layer starts on the reference path, not v = 0",
                                "issue 13", around_reference=True),
    "slow-lr": Variant("a 10x smaller learning rate with 200 warm-up steps slows the collapse away",
                       "issue 13", lr=5e-5, warmup=200),
    "weak-tilt": Variant("tau = 0.5 instead of 2: the modes are separated by less improbable regions",
                         "issue 13 (the role of tau delta)", tau=0.5),
    "start-at-target": Variant("q* is an attracting fixed point: 500 steps on exact samples of q*, then the "
                               "paper's update", "Adjoint Sampling, Theorem C.3 (fixed point)", exact_start=500),
    "target-endpoints": Variant("diagnostic: every endpoint an exact sample of q*", "issue 13", endpoints="target"),
    "reference-weighted": Variant("endpoints from the reference rho with self-normalised weights exp(tau Q): the "
                                  "exact target, no on-policy feedback (batch 1024)", "importance sampling",
                                  endpoints="reference-weighted", batch_size=1024),
    "flow-weighted": Variant("on-policy endpoints reweighted by q*/q_phi (the Euler map's exact density): a "
                             "restoring force on the mode weights", "importance sampling",
                             endpoints="flow-weighted"),
    "flow-tempered": Variant("the same with tempered weights (q*/q_phi)^0.5: still q* at the fixed point, less "
                             "variance, so the flow can sharpen", "tempered importance sampling",
                             endpoints="flow-weighted", weight_power=0.5),
}


class StudyFlow(nn.Module):
    """The toy's refinement flow (FlowRefinement's velocity field on the fixed proposal), optionally v_0 + net."""

    def __init__(self, around_reference: bool, hidden=(256, 256, 256), flow_steps: int = 32):
        super().__init__()
        self.velocity = VelocityField(1 + ACT_DIM, ACT_DIM, hidden, zero_last=True)  # as FlowRefinement(1, 2, ...)
        self.around_reference, self.flow_steps = around_reference, flow_steps
        self.register_buffer("cond", torch.cat([torch.zeros(1), PROPOSAL.float()])[None])

    def forward(self, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        v = self.velocity(self.cond.expand(y.shape[0], -1), y, t)
        return v + reference_velocity(y, t) if self.around_reference else v

    def sample(self, n: int):
        """(a~, log q, log q_euler) as trainer/studies/toy.py's methods return them, for its `estimate_kl`."""
        y, *log_q_y = ode_sample_with_log_prob(self, torch.randn(n, ACT_DIM), self.flow_steps)
        return refined(y), *(lq - ACT_DIM * math.log(DELTA) for lq in log_q_y)  # a~ = a + delta y is affine


def refined(y: torch.Tensor) -> torch.Tensor:
    return PROPOSAL.to(y) + DELTA * y                     # a~ = a + delta y


@torch.no_grad()
def draw_endpoints(kind: str, flow: StudyFlow, n: int, tau: float) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(y1, log importance weight or None) for one batch.

    flow:               y1 = ODE_v(y0), the paper's forward rollout (Alg. PReFlow).
    flow-weighted:      the same, weighted by q*(y1)/q_phi(y1), q_phi being the exact density of the Euler map.
    reference-weighted: y1 ~ rho = N(0, I), weighted by q*/rho ∝ exp(tau Q).
    target:             exact samples of q*, unweighted.
    """
    if kind == "flow":
        return euler_rollout(flow, torch.randn(n, ACT_DIM), flow.flow_steps), None
    if kind == "flow-weighted":
        y1, _, log_q = ode_sample_with_log_prob(flow, torch.randn(n, ACT_DIM), flow.flow_steps)
        return y1, gaussian_log_prob(y1) + tau * critic(refined(y1)) - log_q
    if kind == "reference-weighted":
        y1 = torch.randn(n, ACT_DIM)
        return y1, tau * critic(refined(y1))
    if kind == "target":
        return ((sample_target(n, tau) - PROPOSAL) / DELTA).float(), None
    raise ConfigError(f"unknown endpoints {kind!r}; choose one of {', '.join(ENDPOINTS)}")


class EndpointBuffer:
    """FIFO of the last `batches` generated batches (Adjoint Sampling keeps one); minibatches drawn uniformly."""

    def __init__(self, batches: int):
        self.batches, self.items = batches, []

    def push(self, y1: torch.Tensor, log_w: torch.Tensor | None):
        self.items = (self.items + [(y1, log_w)])[-self.batches:]

    def sample(self, n: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        y1 = torch.cat([y for y, _ in self.items])
        log_w = None if self.items[0][1] is None else torch.cat([w for _, w in self.items])
        if len(self.items) == 1:
            return y1, log_w
        idx = torch.randint(len(y1), (n,))
        return y1[idx], None if log_w is None else log_w[idx]


def regression_loss(flow: StudyFlow, y1: torch.Tensor, log_w: torch.Tensor | None, tau: float,
                    time_weight: bool, weight_power: float = 1.0) -> torch.Tensor:
    """eq. actor-loss on the bridge of eq. reference-bridge, with optional sample and time weights."""
    grad_q = critic_grad(refined(y1)).to(y1.dtype)
    t = torch.rand(len(y1), 1)
    y_t = reference_bridge(y1, t, torch.randn_like(y1))                   # eq. reference-bridge
    v_tgt = refinement_velocity_target(y_t, t, grad_q, tau, DELTA)       # eq. vtgt
    err = ((flow(y_t, t) - v_tgt) ** 2).sum(-1)
    w = torch.ones_like(err) if log_w is None else torch.softmax(weight_power * log_w.float(), 0) * len(err)
    if time_weight:
        w_t = (2 * t / (1 - t).clamp_min(1e-3)).squeeze(-1)              # eq. app-velocity-weight
        w = w * w_t / w_t.mean()
    return (w * err).mean()


def measure(flow: StudyFlow, n: int, tau: float) -> dict:
    """kl_euler (the exact density of the sampler) and the fraction of samples near each mode."""
    result = estimate_kl(flow, n, tau)
    return {"kl_euler": result["kl_euler"], "fractions": mode_fractions(result["actions"])}


def train_variant(name: str, variant: Variant, seed: int, steps: int, eval_samples: int = 10_000,
                  eval_points: int = 16) -> list[dict]:
    """One run; returns a row per evaluation (intermediate ones on a fifth of `eval_samples`)."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    flow = StudyFlow(variant.around_reference)
    opt = torch.optim.Adam(flow.parameters(), lr=variant.lr)
    warm = lambda s: min(1.0, (s + 1) / variant.warmup) if variant.warmup else 1.0
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s / max(steps, 1)) * warm(s))
    buffer, rows, start = EndpointBuffer(variant.buffer_batches), [], time.time()
    evals = set(eval_steps(steps, eval_points))
    for step in range(steps + 1):
        if step in evals:
            m = measure(flow, eval_samples if step == steps else max(eval_samples // 5, 2), variant.tau)
            rows.append({"variant": name, "seed": seed, "step": step, "kl_euler": m["kl_euler"],
                         **{f"near_mu{i + 1}": f for i, f in enumerate(m["fractions"])},
                         "wall_s": time.time() - start})
        if step == steps:
            return rows
        kind = "target" if step < variant.exact_start else variant.endpoints
        if step % variant.regressions_per_batch == 0 or step == variant.exact_start:
            buffer.push(*draw_endpoints(kind, flow, variant.batch_size, variant.tau))
        loss = regression_loss(flow, *buffer.sample(variant.batch_size), variant.tau, variant.time_weight,
                               variant.weight_power)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(flow.parameters(), 1.0)
        opt.step()
        sched.step()


def summarise(rows: list[dict]) -> dict:
    """Per variant: final fractions (mean, sd over seeds), the largest gap to the target's, kl_euler."""
    out = {}
    for name in dict.fromkeys(r["variant"] for r in rows):
        final = [r for r in rows if r["variant"] == name and r["step"] == max(x["step"] for x in rows
                                                                              if x["variant"] == name)]
        target = target_mode_fractions(VARIANTS[name].tau)
        fr = np.array([[r[f"near_mu{i + 1}"] for i in range(3)] for r in final])
        kl = np.array([r["kl_euler"] for r in final])
        out[name] = {"hypothesis": VARIANTS[name].hypothesis, "source": VARIANTS[name].source,
                     "variant": asdict(VARIANTS[name]), "seeds": [r["seed"] for r in final],
                     "target_fractions": target, "fractions_mean": fr.mean(0).tolist(),
                     "fractions_sd": fr.std(0).tolist(),
                     "max_gap_per_seed": np.abs(fr - np.array(target)).max(1).tolist(),
                     "all_modes_within_0.05": bool((np.abs(fr - np.array(target)).max(1) <= 0.05).all()),
                     "kl_euler_mean": kl.mean().item(), "kl_euler_sd": kl.std().item(),
                     "wall_s_per_run": float(np.mean([r["wall_s"] for r in final]))}
    return out


def plot_study(rows: list[dict], out: Path) -> None:
    """modes.png: near-mode fractions per variant (seeds thin, target dashed); kl.png: kl_euler per variant."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    names = list(dict.fromkeys(r["variant"] for r in rows))
    cols = min(len(names), 4)
    rows_of_panels = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows_of_panels, cols, figsize=(3.6 * cols, 2.9 * rows_of_panels), squeeze=False,
                             sharey=True)
    colors = ("tab:blue", "tab:green", "tab:red")
    last = max(r["step"] for r in rows)
    for ax, name in zip(axes.flat, names):
        for seed in sorted({r["seed"] for r in rows if r["variant"] == name}):
            run = [r for r in rows if r["variant"] == name and r["seed"] == seed]
            steps = np.maximum([r["step"] for r in run], 1)
            for i, c in enumerate(colors):
                ax.plot(steps, [r[f"near_mu{i + 1}"] for r in run], "o-", ms=2, lw=1, color=c, alpha=0.8,
                        label=f"near $\\mu_{i + 1}$" if seed == 0 else None)
        for i, f in enumerate(target_mode_fractions(VARIANTS[name].tau)):
            ax.axhline(f, ls="--", lw=0.8, color=colors[i])
        single = all(r["step"] == last for r in rows if r["variant"] == name)
        ax.set(xscale="log", title=name + (" (final values only)" if single else ""), xlabel="step (0 drawn at 1)",
               ylim=(-0.02, 1.02), xlim=(0.8, last * 1.3))
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("fraction of samples")
    axes[0, 0].legend(fontsize=7, title="dashed: target", title_fontsize=7)
    for ax in axes.flat[len(names):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(out / "modes.png", dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for k, name in enumerate(names):
        for seed in sorted({r["seed"] for r in rows if r["variant"] == name}):
            run = [r for r in rows if r["variant"] == name and r["seed"] == seed]
            first = seed == run[0]["seed"] and seed == min(x["seed"] for x in rows)
            ax.plot(np.maximum([r["step"] for r in run], 1), [r["kl_euler"] for r in run], "o-", ms=2.5, lw=1,
                    color=f"C{k}", label=name if first else None)
    ax.axhline(-math.log(target_mode_fractions()[2]), ls=":", color="k", lw=0.8, label="one-mode bound (tau=2)")
    ax.set(xscale="log", yscale="log", xlabel="step (0 drawn at 1)",
           ylabel="kl_euler  KL(q || q*)  (weak-tilt: its own q*)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "kl.png", dpi=100)
    plt.close(fig)


def _run_one(job):
    return train_variant(*job)


def run_study(names: list[str], seeds: list[int], steps: int, out: Path, jobs: int = 2, eval_samples: int = 10_000,
              log=print) -> dict:
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise ConfigError(f"unknown variant(s) {', '.join(unknown)}; choose from {', '.join(VARIANTS)}")
    out.mkdir(parents=True, exist_ok=True)
    work = [(n, VARIANTS[n], s, steps, eval_samples) for n in names for s in seeds]
    rows = []
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for job, result in zip(work, pool.map(_run_one, work)):
            final = result[-1]
            log(f"[toy-study] {job[0]:<20s} seed {job[2]}: near mu_1,2,3 "
                + " ".join(f"{final[f'near_mu{i + 1}']:.3f}" for i in range(3))
                + f"  kl_euler {final['kl_euler']:.3f}  {final['wall_s']:.0f} s")
            rows += result
            write_rows(rows, out)  # after every run, so a stopped study keeps what it finished (--combine reads it)
    return write_outputs(rows, out)


def read_rows(paths: list[Path]) -> list[dict]:
    """Rows of earlier runs' study.csv files (numbers parsed), to summarise and plot them together."""
    rows = []
    for path in paths:
        with open(path / "study.csv" if path.is_dir() else path) as f:
            rows += [{k: v if k == "variant" else (int(v) if k in ("seed", "step") else float(v)) for k, v in r.items()}
                     for r in csv.DictReader(f)]
    return rows


def write_rows(rows: list[dict], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "study.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def write_outputs(rows: list[dict], out: Path) -> dict:
    write_rows(rows, out)
    summary = summarise(rows)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_study(rows, out)
    return summary


def markdown_table(summary: dict) -> str:
    """One row per variant: final near-mode fractions (mean ± sd over seeds), the largest gap, kl_euler."""
    rows = [[f"`{name}`", s["hypothesis"],
             *(f"{m:.3f} ± {sd:.3f}" for m, sd in zip(s["fractions_mean"], s["fractions_sd"])),
             " / ".join(f"{f:.3f}" for f in s["target_fractions"]),
             " / ".join(f"{g:.2f}" for g in s["max_gap_per_seed"]),
             f"{s['kl_euler_mean']:.2f} ± {s['kl_euler_sd']:.2f}"] for name, s in summary.items()]
    header = ["variant", "hypothesis", "near μ₁", "near μ₂", "near μ₃", "target", "largest gap (per seed)", "kl_euler"]
    return "\n".join(table(header, rows)) + "\n"


def add_arguments(p) -> None:
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of: {', '.join(VARIANTS)}")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--jobs", type=int, default=2, help="parallel processes (one torch thread each)")
    p.add_argument("--eval-samples", type=int, default=10_000, help="samples of the final measurement")
    p.add_argument("--out", default="runs/toy-study")
    p.add_argument("--combine", default=None, help="comma list of earlier --out folders: summarise and plot their "
                                                   "runs together into --out instead of training")
    p.add_argument("--markdown", default=None, help="write the results table here")


def run(args) -> dict:
    names = [n for n in args.variants.split(",") if n]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    if args.combine:
        summary = write_outputs(read_rows([Path(d) for d in args.combine.split(",") if d]), Path(args.out))
    else:
        summary = run_study(names, seeds, args.steps, Path(args.out), args.jobs, args.eval_samples)
    if args.markdown:
        Path(args.markdown).write_text(markdown_table(summary))
    for name, s in summary.items():
        print(f"{name:<20s} near mu_1,2,3 " + " ".join(f"{m:.3f}±{sd:.3f}" for m, sd in
                                                     zip(s["fractions_mean"], s["fractions_sd"]))
              + f"  (target {' '.join(f'{f:.3f}' for f in s['target_fractions'])})  kl_euler "
              f"{s['kl_euler_mean']:.3f}±{s['kl_euler_sd']:.3f}  all within 0.05: {s['all_modes_within_0.05']}")
    return summary
