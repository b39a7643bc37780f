"""The toy experiment (App. toy-edit-family): output files per method, the ODE log-density, QAM's lean adjoint,
and that the refinement flow actually learns."""
import csv
import json
import math

import numpy as np
import pytest
import torch

from trainer.cli import main
from trainer.studies.toy import (
    DELTA,
    PROPOSAL,
    TAU,
    ToyConfig,
    behavior_velocity,
    critic_grad,
    gaussian_log_prob,
    memoryless_sigma,
    ode_sample_with_log_prob,
    qam_adjoint_targets,
    train_toy,
)

F64 = torch.float64


@pytest.mark.parametrize("method", ["flow", "gaussian", "qam"])
def test_toy_command_writes_samples_kl_and_png(method, tmp_path):
    out = tmp_path / method
    rc = main(["toy", "--method", method, "--steps", "2", "--batch-size", "32", "--seed", "1", "--out", str(out),
               "--json", str(tmp_path / "summary.json")])
    assert rc == 0
    actions = np.load(out / "samples.npz")["actions"]
    assert actions.ndim == 2 and actions.shape[1] == 2 and actions.shape[0] >= 10_000
    assert np.isfinite(actions).all()
    with open(out / "kl.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["step", "kl", "kl_euler"]
    assert [int(r["step"]) for r in rows] == [0, 1, 2]
    assert all(math.isfinite(float(r["kl"])) and math.isfinite(float(r["kl_euler"])) for r in rows)
    if method == "gaussian":  # closed-form density: no discretisation, the two estimates are the same number
        assert all(r["kl"] == r["kl_euler"] for r in rows)
    assert (out / "toy.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["method"] == method and len(summary["mode_fractions"]) == 3


def _behavior_slope(t: float) -> float:
    """f_beta(x, t) is affine in x with the same slope c(t) in every coordinate."""
    t = torch.full((1, 1), t, dtype=F64)
    ones, zeros = torch.ones(1, 2, dtype=F64), torch.zeros(1, 2, dtype=F64)
    return (behavior_velocity(ones, t) - behavior_velocity(zeros, t))[0, 0].item()


def test_ode_log_density_of_the_closed_form_behavior_flow():
    """The rectified flow N(0, I) -> N(a, delta^2 I) is linear, so its endpoint laws are known exactly: the
    divergence-integrated log-density must match N(a, delta^2 I), and the Euler log-det the Euler map's own law."""
    torch.manual_seed(0)
    steps = 128
    x0 = torch.randn(5000, 2, dtype=F64)
    x1, log_q, log_q_euler = ode_sample_with_log_prob(behavior_velocity, x0, steps)
    assert torch.allclose(x1.mean(0), PROPOSAL, atol=0.03)
    assert torch.allclose(x1.std(0), torch.full((2,), DELTA, dtype=F64), rtol=0.03)
    # O(h) Euler error: ~0.007 nats at 128 steps; a wrong sign or a missing trace term is off by >= 1 nat.
    assert (log_q - gaussian_log_prob(x1, PROPOSAL, DELTA)).abs().mean() < 0.02
    gain = math.prod(1 + _behavior_slope(i / steps) / steps for i in range(steps))  # x1 = gain * x0 + const
    assert torch.allclose(log_q_euler, gaussian_log_prob(x0) - 2 * math.log(gain), atol=1e-9)


def test_qam_lean_adjoint_is_one_vjp_through_the_reference_drift_maps():
    """For the linear reference, the step-by-step lean adjoint lambda_i equals a single autograd VJP of
    lambda(1) = -tau grad Q(x_1) through the composed maps x -> x + h (2 f_beta(x, t + h) - x / (t + h)),
    QAM's discretisation of eq. lean-adjoint (docs/qam-reference.md §7)."""
    torch.manual_seed(0)
    steps, h = 8, 1.0 / 8
    seen = {}

    def terminal_grad(x1):
        seen["x1"] = x1
        return critic_grad(x1)

    fast = lambda x, t: behavior_velocity(x, t) + 0.3 * torch.sin(3 * x)  # noqa: E731  any flow drives the SDE
    xs, ts, adjs = qam_adjoint_targets(fast, behavior_velocity, torch.randn(5, 2, dtype=F64), steps, terminal_grad, TAU)
    assert xs.shape == adjs.shape == (steps, 5, 2)
    assert torch.allclose(ts, torch.arange(steps, dtype=F64) * h)
    lam1 = -TAU * critic_grad(seen["x1"])

    def reference_maps(x, first):
        for k in range(first, steps):
            x = x + h * (2 * behavior_velocity(x, ts[k] + h) - x / (ts[k] + h))
        return x

    for i in range(steps):
        _, vjp = torch.autograd.functional.vjp(lambda x: reference_maps(x, i), xs[i], lam1)
        assert torch.allclose(adjs[i], vjp, rtol=1e-10, atol=1e-10)
    assert torch.isfinite(memoryless_sigma(ts[:, None], h)).all()


def test_refinement_flow_learns_at_a_small_budget():
    """200 cheap steps of eq. actor-loss (small net, lr 2e-3) cut KL(q || q*) from the reference's ~5.4 nats to
    under 1.1 (it reaches ~0.4)."""
    cfg = ToyConfig(method="flow", steps=200, batch_size=128, hidden=(128, 128), flow_steps=16, lr=2e-3,
                    eval_points=2, eval_samples=4000, curve_samples=4000, seed=0)
    torch.set_num_threads(1)
    _, history = train_toy(cfg, log=lambda *_: None)
    assert history[0]["kl"] > 5.0
    assert history[-1]["kl"] < 0.2 * history[0]["kl"]


# --- the mode-collapse study (trainer/studies/toy_study.py) ------------------------------------------------
@pytest.mark.unit
def test_exact_target_samples_have_the_target_mode_fractions():
    from trainer.studies.toy import mode_fractions, sample_target, target_mode_fractions

    fractions = mode_fractions(sample_target(200_000, generator=torch.Generator().manual_seed(0)))
    assert np.allclose(fractions, target_mode_fractions(), atol=0.005)


@pytest.mark.unit
def test_importance_weights_recover_the_target_from_reference_and_from_the_flow():
    """Self-normalised weights q*/q turn reference (or initial-flow) samples into the target's mode fractions;
    at initialisation the flow is the identity map, so its Euler density is rho's and both weights agree."""
    from trainer.studies.toy import MEANS, MODE_RADIUS, target_mode_fractions
    from trainer.studies.toy_study import StudyFlow, draw_endpoints, refined

    torch.manual_seed(0)
    y1, log_w = draw_endpoints("reference-weighted", StudyFlow(False), 400_000, TAU)
    near = torch.cdist(refined(y1).double(), MEANS) < MODE_RADIUS
    weighted = (torch.softmax(log_w, 0)[:, None] * near).sum(0).tolist()
    assert np.allclose(weighted, target_mode_fractions(), atol=0.03)

    y1f, log_wf = draw_endpoints("flow-weighted", StudyFlow(False), 2000, TAU)
    assert torch.allclose(log_wf, TAU * critic_from(y1f), atol=1e-4)


def critic_from(y):
    from trainer.studies.toy import critic
    from trainer.studies.toy_study import refined
    return critic(refined(y))


@pytest.mark.slow  # a whole command end to end
def test_toy_study_command_writes_rows_summary_and_plots(tmp_path):
    out = tmp_path / "study"
    rc = main(["toy-study", "--variants", "paper,replay,flow-weighted,reference-weighted", "--seeds", "0",
               "--steps", "2", "--jobs", "1", "--eval-samples", "300", "--out", str(out)])
    assert rc == 0
    with open(out / "study.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["variant"] for r in rows} == {"paper", "replay", "flow-weighted", "reference-weighted"}
    assert all(math.isfinite(float(r["kl_euler"])) for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["paper"]["target_fractions"] == pytest.approx([0.219, 0.219, 0.561], abs=0.001)
    assert (out / "modes.png").read_bytes()[:4] == b"\x89PNG" and (out / "kl.png").stat().st_size > 0
    assert main(["toy-study", "--variants", "nope", "--out", str(out)]) == 2
