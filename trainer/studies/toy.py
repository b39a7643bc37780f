"""The three-peak bandit (App. toy-edit-family, Fig. toy_qvpo, Fig. toy-kl).

One fixed proposal a, a fixed analytic critic Q(a~), and three ways to extract a policy from it:

- `flow`:     PReFlow's refinement flow q_phi(y), a~ = a + delta y (eq. vtgt, eq. actor-loss);
- `gaussian`: the learned Gaussian refinement on the same conditional objective;
- `qam`:      QAM, adjoint matching of a full action-space flow against the behavior flow, here the
              closed-form rectified flow of pi_beta = N(a, delta^2 I) (eq. memoryless-sde .. adjoint matching).

All three target the same law q*(a~) ∝ N(a~; a, delta^2 I) exp(tau Q(a~)) (= q*(y) under a~ = a + delta y),
so one KL(q || q*) estimator in action space compares them. Flow log-densities come from the
instantaneous change of variables along the Euler ODE path with the exact 2x2 Jacobian trace (`kl`);
`kl_euler` uses the exact log-det of each Euler step instead, i.e. the density of the samples actually drawn.
At 32 steps the two differ by O(h) (0.1-0.5 nats on sharply peaked flows: see README, "Toy experiment").

    preflow toy --method flow --out runs/toy/flow          # reduced budget, ~2-3 min on 2 cores
    preflow toy --method qam --paper --out runs/toy/qam    # the paper's 100K steps and batch sizes
"""
from __future__ import annotations

import csv
import functools
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from trainer.agents.qam import memoryless_sigma, qam_adjoint_targets
from trainer.device import resolve_device
from trainer.errors import ConfigError
from trainer.flows import euler_rollout
from trainer.networks import VelocityField
from trainer.refinement import FlowRefinement, GaussianRefinement

# --- the problem (App. toy-edit-family) -----------------------------------------------------------
W, SIGMA = 1.5, 0.2                                  # peak weight; width 0.2 instead of QVPO's 0.1
MEANS = torch.tensor([[-1.35, 0.65], [-0.65, 1.35], [-1.61, 1.61]], dtype=torch.float64)
PROPOSAL = torch.tensor([-1.40, 1.40], dtype=torch.float64)
DELTA, TAU = 0.5, 2.0
MODE_RADIUS = 2 * SIGMA   # a sample "is at" mode i within this distance; the modes are ~1.0 apart
ACT_DIM = 2

METHODS = ("flow", "gaussian", "qam")
# The paper's budget (App. toy-edit-family) and the reduced defaults that fit ~2-3 min on 2 CPU cores.
# The defaults keep every per-step constant of the paper (network, 32 Euler steps, lr schedule, clip)
# and shrink only the step count and batch; QAM's step regresses all 32 times of each trajectory, so it
# gets a smaller batch for a similar wall time.
PAPER = {"steps": 100_000, "eval_samples": 100_000, "curve_samples": 100_000,
         "batch_size": {"flow": 4096, "gaussian": 32_768, "qam": 4096}}
DEFAULT_STEPS = 2000
DEFAULT_BATCH = {"flow": 256, "gaussian": 4096, "qam": 64}


@dataclass
class ToyConfig:
    method: str = "flow"
    steps: int = DEFAULT_STEPS
    seed: int = 0
    batch_size: int | None = None       # None: DEFAULT_BATCH[method]
    lr: float = 5e-4                    # eta_0; /10 at 60% and /30 at 90% of training
    grad_clip: float = 1.0              # global norm
    hidden: tuple[int, ...] = (256, 256, 256)
    flow_steps: int = 32
    eval_samples: int = 10_000          # samples of the final KL estimate, saved to samples.npz (n >= 10000)
    curve_samples: int = 2000           # samples per intermediate KL estimate (the exact trace costs 2 backward passes)
    eval_points: int = 12               # log-spaced KL evaluations (Fig. toy-kl has log axes)
    threads: int = 1
    device: str = "cpu"                 # where the networks train and sample (trainer/device.py)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"unknown toy method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.steps < 0 or min(self.eval_samples, self.curve_samples) < 2:
            raise ConfigError(f"need steps >= 0 and at least 2 KL samples, got {self.steps=} {self.eval_samples=} "
                             f"{self.curve_samples=}")
        if self.batch_size is None:
            self.batch_size = DEFAULT_BATCH[self.method]


def toy_config(method: str, paper: bool = False, **overrides) -> ToyConfig:
    """The reduced defaults, or the paper's budget (`paper=True`); overrides that are not None win."""
    base = dict(PAPER, batch_size=PAPER["batch_size"].get(method)) if paper else {}
    return ToyConfig(method=method, **{**base, **{k: v for k, v in overrides.items() if v is not None}})


# --- critic and target ----------------------------------------------------------------------------
def critic(actions: torch.Tensor) -> torch.Tensor:
    """Q(a~) = sum_i w / (2 pi sigma^2) exp(-||a~ - mu_i||^2 / (2 sigma^2)): QVPO's reward as a fixed critic."""
    sq = ((actions[:, None, :] - MEANS.to(actions)) ** 2).sum(-1)
    return (W / (2 * math.pi * SIGMA ** 2) * torch.exp(-sq / (2 * SIGMA ** 2))).sum(-1)


def critic_grad(actions: torch.Tensor) -> torch.Tensor:
    """grad_{a~} Q(a~), without keeping a graph (the targets are held fixed in every loss)."""
    with torch.enable_grad():
        a = actions.detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(critic(a).sum(), a)
    return grad


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor | float = 0.0, std: torch.Tensor | float = 1.0):
    return torch.distributions.Normal(mean, std).log_prob(x).sum(-1)


def _log_target_unnormalised(actions: torch.Tensor, tau: float = TAU) -> torch.Tensor:
    """log N(a~; a, delta^2 I) + tau Q(a~): the Gibbs target of eq. gibbs-policy with pi_beta = N(a, delta^2 I)."""
    return gaussian_log_prob(actions, PROPOSAL.to(actions), DELTA) + tau * critic(actions)


def _grid(half_width: float = 6 * DELTA, n: int = 1201):
    """A square grid around the proposal covering +-6 reference std; returns (points (n*n, 2), cell area)."""
    axis = torch.linspace(-half_width, half_width, n, dtype=torch.float64)
    gx, gy = torch.meshgrid(axis + PROPOSAL[0], axis + PROPOSAL[1], indexing="xy")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], -1), (axis[1] - axis[0]).item() ** 2


@functools.lru_cache(maxsize=None)
def log_normaliser(tau: float = TAU) -> float:
    """log Z of the target by quadrature: the peaks are 0.2 wide, the grid spacing 0.005."""
    points, area = _grid()
    return (torch.logsumexp(_log_target_unnormalised(points, tau), 0) + math.log(area)).item()


def log_target(actions: torch.Tensor, tau: float = TAU) -> torch.Tensor:
    """log q*(a~), normalised."""
    return _log_target_unnormalised(actions.double(), tau) - log_normaliser(tau)


def sample_target(n: int, tau: float = TAU, generator: torch.Generator | None = None) -> torch.Tensor:
    """n exact samples of q*(a~): a grid cell drawn by its quadrature mass, then a uniform point inside it."""
    points, area = _grid()
    cells = torch.multinomial(torch.softmax(_log_target_unnormalised(points, tau), 0), n, replacement=True,
                              generator=generator)
    jitter = (torch.rand(n, ACT_DIM, dtype=points.dtype, generator=generator) - 0.5) * math.sqrt(area)
    return points[cells] + jitter


def mode_fractions(actions: torch.Tensor) -> list[float]:
    """Fraction of samples within MODE_RADIUS of each mean mu_1, mu_2, mu_3."""
    dist = torch.cdist(actions.double(), MEANS)
    return (dist < MODE_RADIUS).double().mean(0).tolist()


@functools.lru_cache(maxsize=None)
def target_mode_fractions(tau: float = TAU) -> list[float]:
    """The same fractions under q* itself, by quadrature."""
    points, _ = _grid()
    p = torch.softmax(_log_target_unnormalised(points, tau), 0)
    return [(p * (torch.cdist(points, MEANS)[:, i] < MODE_RADIUS)).sum().item() for i in range(3)]


# --- flow log-density -----------------------------------------------------------------------------
def ode_sample_with_log_prob(velocity, x0: torch.Tensor, steps: int):
    """x1 = ODE_f(x0) with log q(x1) = log N(x0; 0, I) - int_0^1 tr(df/dx)(x_t, t) dt.

    The instantaneous change of variables, integrated by `euler_rollout` on the augmented state
    (x, log q, log q_euler), so x1 is exactly the sample the policy's own rollout produces. The 2x2
    Jacobian is exact (one autograd pass per action dimension, no Hutchinson estimator).
    Returns (x1, log_q, log_q_euler): log_q_euler = log N(x0) - sum_i log|det(I + h J_i)| is the exact
    density of the discrete Euler map itself, a cross-check on the O(h) gap between the two.
    """
    dim, h = x0.shape[-1], 1.0 / steps
    eye = torch.eye(dim, dtype=x0.dtype)

    def augmented(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        with torch.enable_grad():
            x = z[:, :dim].detach().requires_grad_(True)
            v = velocity(x, t)
            # Row i of the Jacobian: each sample's v depends only on its own x, so grad of the batch sum
            # is per-sample.
            jac = torch.stack([torch.autograd.grad(v[:, i].sum(), x, retain_graph=i < dim - 1)[0]
                               for i in range(dim)], 1)
        trace = jac.diagonal(dim1=1, dim2=2).sum(-1)
        log_det_step = torch.linalg.slogdet(eye + h * jac).logabsdet  # euler_rollout multiplies by h
        return torch.cat([v.detach(), -trace[:, None], -log_det_step[:, None] / h], -1)

    log_q0 = gaussian_log_prob(x0)[:, None]
    z1 = euler_rollout(augmented, torch.cat([x0, log_q0, log_q0], -1), steps)
    return z1[:, :dim], z1[:, dim], z1[:, dim + 1]


# --- the reference flow and QAM's adjoint matching ------------------------------------------------
def behavior_velocity(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Closed-form rectified flow N(0, I) -> pi_beta = N(a, delta^2 I): f_beta(x, t) = E[x1 - x0 | x_t = x].

    With x_t = (1-t) x0 + t x1 (eq. flow-matching), x_t ~ N(t a, s_t^2 I), s_t^2 = (1-t)^2 + t^2 delta^2, and
    Cov(x1 - x0, x_t) = t delta^2 - (1-t); Gaussian conditioning gives the linear field below.
    """
    a = PROPOSAL.to(x)
    s2 = (1 - t) ** 2 + (t * DELTA) ** 2
    return a + (t * DELTA ** 2 - (1 - t)) / s2 * (x - t * a)


# --- the three methods: loss(batch_size) -> (loss, info); sample(n) -> (a~, log q, log q_euler) -----
# log q is the density the KL reports (ODE change of variables for flows, closed form for the Gaussian);
# log q_euler is the exact density of the discretised sampler (equal to log q for the Gaussian).
def _context(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A constant dummy observation (dim 1) and the fixed proposal, batched."""
    return torch.zeros(n, 1), PROPOSAL.float().expand(n, ACT_DIM)


class RefinementToy(nn.Module):
    """A refinement policy from `trainer.refinement` on the fixed proposal: a~ = a + delta y."""

    def __init__(self, refinement: nn.Module):
        super().__init__()
        self.refinement = refinement

    def loss(self, batch_size: int):
        obs, proposal = _context(batch_size)
        loss, info, _ = self.refinement.loss(obs, proposal, lambda o, a: critic_grad(a), lambda o, a: critic(a),
                                             TAU, DELTA)
        return loss, info

    def sample_y(self, n: int):
        raise NotImplementedError

    def sample(self, n: int):
        y, *log_q_y = self.sample_y(n)
        # a~ = a + delta y is affine: log q(a~) = log q(y) - D log delta (and the same holds for q*).
        return PROPOSAL.float() + DELTA * y, *(lq - ACT_DIM * math.log(DELTA) for lq in log_q_y)


class FlowRefinementToy(RefinementToy):
    def __init__(self, cfg: ToyConfig):
        super().__init__(FlowRefinement(1, ACT_DIM, cfg.hidden, cfg.flow_steps))

    def sample_y(self, n):
        obs, proposal = _context(n)
        cond = torch.cat([obs, proposal], -1)
        return ode_sample_with_log_prob(lambda y, t: self.refinement.velocity(cond, y, t), torch.randn(n, ACT_DIM),
                                        self.refinement.flow_steps)


class GaussianRefinementToy(RefinementToy):
    def __init__(self, cfg: ToyConfig):
        super().__init__(GaussianRefinement(1, ACT_DIM, cfg.hidden))

    def sample_y(self, n):
        obs, proposal = _context(n)
        mean, log_std = self.refinement._dist(obs, proposal)
        y = self.refinement.sample(obs, proposal, torch.randn(n, ACT_DIM))
        log_q = gaussian_log_prob(y, mean, log_std.exp())  # closed form
        return y, log_q, log_q


class QAMToy(nn.Module):
    """QAM in action space, fine-tuning the behavior flow: f_theta = f_beta + g_theta.

    g_theta starts at zero (zero output layer), so the policy starts exactly at pi_beta like the
    refinement policies start at their reference; this is QAM's `residual=True` form.
    """

    def __init__(self, cfg: ToyConfig):
        super().__init__()
        self.residual = VelocityField(1, ACT_DIM, cfg.hidden, zero_last=True)
        self.flow_steps = cfg.flow_steps

    def fine_tuned_minus_reference(self, x, t):
        return self.residual(torch.zeros(x.shape[0], 1), x, t)

    def velocity(self, x, t):
        return behavior_velocity(x, t) + self.fine_tuned_minus_reference(x, t)

    def loss(self, batch_size: int):
        T = self.flow_steps
        xs, ts, adjs = qam_adjoint_targets(self.velocity, behavior_velocity, torch.randn(batch_size, ACT_DIM), T,
                                           critic_grad, TAU)
        x, t = xs.reshape(T * batch_size, ACT_DIM), ts.repeat_interleave(batch_size)[:, None]
        sigma = memoryless_sigma(t, 1.0 / T)
        # eq. adjoint matching: || 2 (f_theta - f_beta) / sigma_t + sigma_t lambda_t ||^2, summed over t as QAM does
        residual = 2 * self.fine_tuned_minus_reference(x, t) / sigma + sigma * adjs.reshape(-1, ACT_DIM)
        loss = (residual ** 2).sum(-1).view(T, batch_size).sum(0).mean()
        return loss, {"qam/adj_loss": loss.detach(), "qam/adj_norm": adjs[0].norm(dim=-1).mean()}

    def sample(self, n: int):
        return ode_sample_with_log_prob(self.velocity, torch.randn(n, ACT_DIM), self.flow_steps)


TOY_METHODS = {"flow": FlowRefinementToy, "gaussian": GaussianRefinementToy, "qam": QAMToy}


# --- training, evaluation, outputs ----------------------------------------------------------------
def lr_factor(progress: float) -> float:
    """eta_0 until 60% of training, eta_0/10 until 90%, then eta_0/30 (App. toy-edit-family)."""
    return 1.0 if progress < 0.6 else 0.1 if progress < 0.9 else 1 / 30


def eval_steps(steps: int, points: int) -> list[int]:
    """Step 0 and log-spaced steps up to the last one."""
    if steps == 0:
        return [0]
    return sorted({0, *np.geomspace(1, steps, max(points - 1, 1)).round().astype(int).tolist(), steps})


@torch.no_grad()
def estimate_kl(method: nn.Module, n: int, tau: float = TAU) -> dict:
    """KL(q || q*) = E_{a~ ~ q}[log q(a~) - log q*(a~)] from n samples of q."""
    actions, log_q, log_q_euler = method.sample(n)
    log_p = log_target(actions, tau)
    gap = log_q.double() - log_p
    return {"kl": gap.mean().item(), "stderr": (gap.std() / math.sqrt(n)).item(),
            "kl_euler": (log_q_euler.double() - log_p).mean().item(), "actions": actions}


def train_toy(cfg: ToyConfig, log=print) -> tuple[nn.Module, list[dict]]:
    """Train one method; returns it and the KL history (one dict per evaluation, the last one with samples)."""
    torch.manual_seed(cfg.seed)
    method = TOY_METHODS[cfg.method](cfg)
    optimizer = torch.optim.Adam(method.parameters(), lr=cfg.lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step / max(cfg.steps, 1)))
    evals, history = set(eval_steps(cfg.steps, cfg.eval_points)), []
    for step in range(cfg.steps + 1):
        if step in evals:
            result = estimate_kl(method, cfg.eval_samples if step == cfg.steps else cfg.curve_samples)
            history.append({"step": step, **result})
            modes = " ".join(f"{f:.2f}" for f in mode_fractions(result["actions"]))
            log(f"[toy {cfg.method}] step {step:>6d}  KL {result['kl']:.4f} ± {result['stderr']:.4f}  "
                f"near mu_1,2,3: {modes}")
        if step == cfg.steps:
            break
        loss, _ = method.loss(cfg.batch_size)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(method.parameters(), cfg.grad_clip)
        optimizer.step()
        schedule.step()
    return method, history


def plot_toy(path: Path, actions: np.ndarray, history: list[dict], title: str, kl_label: str,
             max_points: int = 4000) -> None:
    """Left: samples over the target density q*(a~). Right: KL(q || q*) over training (log-log)."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib.lines import Line2D

    lo, hi = PROPOSAL.numpy() - 1.15, PROPOSAL.numpy() + 1.15
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 300), np.linspace(lo[1], hi[1], 300))
    density = log_target(torch.from_numpy(np.stack([gx.ravel(), gy.ravel()], -1))).exp().numpy().reshape(gx.shape)

    fig, (ax, ax_kl) = plt.subplots(1, 2, figsize=(11, 5), gridspec_kw={"width_ratios": [1.1, 1]})
    ax.contourf(gx, gy, density, levels=30, cmap="Greys")
    pts = actions[:max_points]
    ax.scatter(pts[:, 0], pts[:, 1], s=2, alpha=0.3, color="tab:orange", linewidths=0)
    levels = density.max() * np.array([0.02, 0.1, 0.3, 0.6])  # drawn over the samples so covered modes stay visible
    ax.contour(gx, gy, density, levels=levels, colors="k", linewidths=0.6)
    for i, mu in enumerate(MEANS.numpy()):
        ax.add_patch(plt.Circle(mu, MODE_RADIUS, fill=False, ls="--", lw=1, color="tab:blue"))
        ax.annotate(f"$\\mu_{i + 1}$", mu + MODE_RADIUS * 0.75, color="tab:blue")
    ax.scatter(*PROPOSAL.numpy(), marker="*", s=160, color="tab:red", edgecolor="k", zorder=5)
    handles = [Line2D([], [], ls="", marker="o", color="tab:orange", label=f"samples of q ({len(pts)} shown)"),
               Line2D([], [], color="k", lw=0.6, label=r"target $q^\star$ (contours)"),
               Line2D([], [], ls="--", color="tab:blue", label=f"mode radius {MODE_RADIUS:g}"),
               Line2D([], [], ls="", marker="*", ms=10, color="tab:red", mec="k", label="proposal $a$")]
    ax.legend(handles=handles, loc="lower left", fontsize=8)
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal", xlabel=r"$\tilde a_1$", ylabel=r"$\tilde a_2$")
    ax.set_title(title, fontsize=10)

    steps = np.maximum([h["step"] for h in history], 1)
    ax_kl.plot(steps, np.clip([h["kl"] for h in history], 1e-3, None), "o-", label=kl_label)
    if any(h["kl_euler"] != h["kl"] for h in history):
        ax_kl.plot(steps, np.clip([h["kl_euler"] for h in history], 1e-3, None), "s--", ms=4, alpha=0.7,
                   label="exact density of the Euler map (kl_euler)")
    ax_kl.set(xscale="log", yscale="log", xlabel="step (step 0 drawn at 1)", ylabel=r"KL$(q\,\|\,q^\star)$")
    ax_kl.grid(True, which="both", alpha=0.3)
    ax_kl.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_toy(cfg: ToyConfig, out: str | Path, log=print) -> dict:
    """Train, then write samples.npz (`actions`, [n, 2]), kl.csv and toy.png into `out`.

    kl.csv: step, kl (log q from the ODE change of variables; closed form for the Gaussian) and kl_euler
    (log q = the exact density of the Euler map that drew the samples; equal to kl for the Gaussian).
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with torch.device(resolve_device(cfg.device)):  # every tensor the toy makes, on the chosen device
        _, history = train_toy(cfg, log)
    wall = time.perf_counter() - start
    final = history[-1]
    final["actions"] = final["actions"].cpu()
    actions = final["actions"].double().numpy()
    np.savez(out / "samples.npz", actions=actions)
    with open(out / "kl.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", "kl", "kl_euler"])
        writer.writerows((h["step"], f"{h['kl']:.6f}", f"{h['kl_euler']:.6f}") for h in history)
    fractions = mode_fractions(final["actions"])
    title = (f"{cfg.method}: {final['step']} steps, KL {final['kl']:.3f}\n"
             f"near $\\mu_{{1,2,3}}$: " + ", ".join(f"{f:.2f}" for f in fractions)
             + "  (target: " + ", ".join(f"{f:.2f}" for f in target_mode_fractions()) + ")")
    kl_label = "closed-form density (kl)" if cfg.method == "gaussian" else "ODE change of variables (kl)"
    plot_toy(out / "toy.png", actions, history, title, kl_label)
    return {"method": cfg.method, "steps": cfg.steps, "seed": cfg.seed, "batch_size": cfg.batch_size,
            "final_kl": final["kl"], "final_kl_stderr": final["stderr"],
            "final_kl_euler": final["kl_euler"], "initial_kl": history[0]["kl"],
            "mode_fractions": fractions, "target_mode_fractions": target_mode_fractions(),
            "mode_radius": MODE_RADIUS, "samples": len(actions), "wall_s": round(wall, 1),
            "config": asdict(cfg), "out": str(out)}
