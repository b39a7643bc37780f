"""The method's math against independent derivations (paper eq. vtgt, App. control-details)."""
import math

import pytest
import torch

from trainer.agents.base import expectile_loss, pessimistic_value
from trainer.agents.preflow import PReFlowAgent
from trainer.config import AgentConfig
from trainer.flows import (
    euler_rollout,
    reference_bridge,
    reference_variance,
    reference_velocity,
    refinement_velocity_target,
)
from trainer.networks import CriticEnsemble, VelocityField

F64 = torch.float64


def lean_adjoint_autograd(t: float, lam1: torch.Tensor, n: int = 4000) -> torch.Tensor:
    """Solve d(lambda)/dt = -(d b / d y)^T lambda backward from t=1 with autograd Jacobians of the
    reference drift b(y, t) = D(t) y, D(t) = (2t^2 - 1) / (t d(t)) (eq. app-gaussian-reference)."""
    def drift(y, s):
        return (2 * s * s - 1) / (s * (s * s + (1 - s) ** 2)) * y

    lam = lam1.clone()
    y = torch.randn_like(lam1)  # the drift is linear: its Jacobian does not depend on y
    ts = torch.linspace(1.0, t, n + 1, dtype=torch.float64)
    def vjp(s, lam_):
        return torch.autograd.functional.vjp(lambda yy: drift(yy, s), y, lam_)[1]

    for s_hi, s_lo in zip(ts[:-1].tolist(), ts[1:].tolist()):  # Heun steps backward in time
        h = s_hi - s_lo
        k1 = vjp(s_hi, lam)
        k2 = vjp(s_lo, lam + h * k1)
        lam = lam + 0.5 * h * (k1 + k2)  # d(lambda)/d(-t) = J^T lambda
    return lam


@pytest.mark.parametrize("t", [0.1, 0.35, 0.5, 0.8, 0.95])
def test_velocity_target_matches_autograd_lean_adjoint(t):
    torch.manual_seed(0)
    dim, tau, delta = 6, 2.5, 0.3
    grad_q = torch.randn(dim, dtype=F64)    # grad_{a~} Q(s, a~_1)
    y_t = torch.randn(dim, dtype=F64)
    lam1 = -tau * delta * grad_q            # lambda(1) = -tau grad_y Q(s, a + delta y) (chain rule)
    lam_t = lean_adjoint_autograd(t, lam1)
    assert torch.allclose(lam_t, t / reference_variance(torch.tensor(t, dtype=F64)) * lam1, rtol=1e-3, atol=1e-5)
    sigma2 = 2 * (1 - t) / t
    # v0 - sigma^2 lambda / 2
    v_from_adjoint = reference_velocity(y_t, torch.tensor(t, dtype=F64)) - sigma2 / 2 * lam_t
    v_closed = refinement_velocity_target(y_t, torch.tensor(t, dtype=F64), grad_q, tau, delta)
    assert torch.allclose(v_closed, v_from_adjoint, rtol=1e-3, atol=1e-5)


def test_bridge_marginals_match_reference():
    """y_t = t y1 + (1-t) eps with y1, eps ~ N(0, I) has the reference marginal N(0, d(t) I)."""
    torch.manual_seed(1)
    n = 400_000
    for t in (0.0, 0.25, 0.5, 0.9, 1.0):
        tt = torch.full((n, 1), t)
        y = reference_bridge(torch.randn(n, 2), tt, torch.randn(n, 2))
        assert abs(y.mean().item()) < 5e-3
        assert y.var().item() == pytest.approx(t * t + (1 - t) ** 2, rel=1e-2)


def test_reference_flow_preserves_standard_normal():
    """Integrating v0 from N(0, I) keeps the marginal N(0, d(t)) and ends at N(0, I): rho is its terminal law."""
    torch.manual_seed(2)
    y = torch.randn(200_000, 1)
    steps = 400
    for i in range(steps):
        t = torch.tensor((i + 0.5) / steps)
        y = y + reference_velocity(y, t) / steps
    assert y.var().item() == pytest.approx(1.0, rel=2e-2)


def test_pessimistic_value_uses_population_std():
    q = torch.tensor([[1.0, 2.0], [3.0, 6.0]])
    assert torch.allclose(pessimistic_value(q, 0.5), torch.tensor([2.0 - 0.5, 4.0 - 1.0]))


def test_expectile_loss_weights():
    e = torch.tensor([-2.0, 3.0])
    assert torch.allclose(expectile_loss(e, 0.7), torch.tensor([0.3 * 4, 0.7 * 9]))
    assert torch.allclose(expectile_loss(e, 0.5), 0.5 * e ** 2)


def test_critic_ensemble_equals_independent_mlps():
    """The batched ensemble computes exactly what M separate LayerNorm MLPs would."""
    torch.manual_seed(3)
    ens = CriticEnsemble(3, 4, 2, (8, 8)).double()
    obs, act = torch.randn(5, 4, dtype=F64), torch.randn(5, 2, dtype=F64)
    out = ens(obs, act)
    x = torch.cat([obs, act], -1)
    for m in range(3):
        h = x
        for i, (w, b) in enumerate(zip(ens.net.weights, ens.net.biases)):
            h = h @ w[m] + b[m, 0]
            if i < len(ens.net.weights) - 1:
                h = torch.nn.functional.gelu(h, approximate="tanh")
                h = torch.nn.functional.layer_norm(h, h.shape[-1:], eps=1e-6) * ens.net.ln_weights[i][m, 0] \
                    + ens.net.ln_biases[i][m, 0]
        assert torch.allclose(out[m], h.squeeze(-1), atol=1e-10)


@pytest.mark.parametrize("rows", [7, 40])  # 40: the fused oneDNN linear + GELU path
def test_sampling_fast_paths_equal_the_plain_graph_paths(rows):
    """Without a graph, rollouts hoist the condition's share of the first layer and work in place; the
    ensemble does the same in place. Both must equal the plain (graph-recording) computation."""
    torch.manual_seed(4)
    field = VelocityField(6, 5, (32, 32, 32))
    for p in field.parameters():  # nonzero biases everywhere, so the hoisted bias is exercised
        p.data.normal_(0, 0.3)
    cond, x0 = torch.randn(rows, 6), torch.randn(rows, 5)
    plain = euler_rollout(lambda x, t: field(cond, x, t), x0, 10)
    with torch.no_grad():
        fast = field.rollout(cond, x0, 10)
    assert torch.allclose(fast, plain, atol=1e-5, rtol=1e-5)
    assert torch.equal(field.rollout(cond, x0, 10), plain)  # with grad enabled it is the plain path
    t = torch.full((rows, 1), 0.3)
    with torch.no_grad():  # one forward without a graph (QAM's SDE rollout, drift evaluations)
        no_graph = field(cond, x0, t)
    assert torch.allclose(no_graph, field(cond, x0, t), atol=1e-5, rtol=1e-5)
    ens = CriticEnsemble(3, 6, 5, (32, 32))
    for p in ens.parameters():
        p.data.normal_(0, 0.3)
    graph = ens(cond, x0)
    with torch.inference_mode():
        assert torch.allclose(ens(cond, x0), graph, atol=1e-5, rtol=1e-5)


def _agent(**kw):
    cfg = AgentConfig(hidden=(16, 16), num_critics=2, flow_steps=3, horizon=2, **kw)
    return PReFlowAgent(obs_dim=4, action_dim=3, cfg=cfg)


def test_k1_and_zero_delta_reduce_to_behavior_flow():
    """K = 1 with delta = 0 returns exactly the behavior-flow proposal for the same noise."""
    agent = _agent(delta=0.0)
    obs = torch.randn(7, 4)
    g = torch.Generator().manual_seed(5)
    d = agent.act(obs, num_proposals=1, generator=g)
    g2 = torch.Generator().manual_seed(5)
    noise = torch.randn(7, agent.chunk_dim, generator=g2)
    with torch.no_grad():  # the sampling path, as act uses
        assert torch.equal(d.action, agent.propose(obs, noise))
    assert torch.equal(d.selected, torch.zeros(7, dtype=torch.long))
    assert torch.all(d.refinement == 0)


def test_argmax_selects_highest_q_and_refines_it():
    agent = _agent(delta=0.1)
    obs = torch.randn(4, 4)
    d = agent.act(obs, num_proposals=6, selection="argmax", generator=torch.Generator().manual_seed(0))
    assert d.proposals.shape == (4, 6, agent.chunk_dim) and d.q_values.shape == (4, 6)
    assert torch.equal(d.selected, d.q_values.argmax(1))
    chosen = d.proposals[torch.arange(4), d.selected]
    assert torch.allclose(d.action, (chosen + d.refinement).clamp(-1, 1))
    q_direct = agent.q_mean(obs.repeat_interleave(6, 0), d.proposals.view(24, -1)).view(4, 6)
    assert torch.allclose(q_direct, d.q_values)


def test_actions_are_clipped_to_bounds():
    agent = _agent(delta=50.0)  # a huge refinement must still land inside [-1, 1]
    with torch.no_grad():
        agent.refiner.velocity.net.layers[-1].bias.fill_(3.0)
    d = agent.act(torch.randn(16, 4), num_proposals=2)
    assert d.action.abs().max() <= 1.0
    assert (d.action.abs() == 1.0).any()


def test_no_refinement_variant_has_zero_delta():
    agent = _agent(refinement="none", delta=0.1)
    assert float(agent.delta) == 0.0
    loss, info, _ = agent.refinement_loss({"observations": torch.randn(3, 4)})
    assert float(loss) == 0.0


def test_gaussian_refinement_kl_is_zero_at_init():
    agent = _agent(refinement="gaussian")
    _, info, y = agent.refinement_loss({"observations": torch.randn(64, 4)})
    assert info["refine/kl"] == pytest.approx(0.0, abs=1e-6)  # zero-initialised head = N(0, I)


def test_refinement_gradient_flows_only_to_refiner():
    agent = _agent()
    agent.zero_grad()
    loss, _, _ = agent.refinement_loss({"observations": torch.randn(8, 4)})
    loss.backward()
    assert all(p.grad is None for p in agent.critic.parameters())
    assert all(p.grad is None for p in agent.behavior.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.refiner.parameters())


def test_auto_tau_moves_toward_dispersion_target():
    agent = _agent(auto_tau=True, dispersion_target=2.0, tau=10.0)
    # dispersion 1 < c = 2: d L / d log tau = disp - c < 0, so gradient descent raises tau
    loss = agent.temperature_loss(torch.tensor(1.0))
    loss.backward()
    assert agent.log_tau.grad.item() == pytest.approx(-1.0)
    assert math.isclose(float(agent.tau.detach()), 10.0, rel_tol=1e-6)


@pytest.mark.parametrize("method", ["preflow", "qam"])
def test_fused_adam_update_equals_plain_adam(method):
    """The training update runs fused Adam; three updates must land where plain Adam lands."""
    import copy

    from trainer.agents import make_agent
    from trainer.studies.bench_step import synthetic_batch
    from trainer.update import make_optimizer, update_step

    torch.manual_seed(6)
    cfg = AgentConfig(hidden=(32, 32), num_critics=2, flow_steps=3, horizon=2, method=method)
    plain = make_agent(4, 3, cfg)
    fused = copy.deepcopy(plain)
    batch = synthetic_batch(4, 6, 16)
    opts = {"plain": make_optimizer(plain, fused=False), "fused": make_optimizer(fused, fused=True)}
    for step in range(3):
        for name, agent in (("plain", plain), ("fused", fused)):
            torch.manual_seed(100 + step)  # same noise in both updates
            update_step(agent, opts[name], batch)
    for (name, p), q in zip(plain.state_dict().items(), fused.state_dict().values()):
        assert torch.allclose(p, q, atol=1e-6, rtol=1e-5), name
