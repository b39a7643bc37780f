"""`preflow refine-probe` and the action-noise option, on a real tiny checkpoint and generated data."""
import json

import numpy as np
import pytest
import torch

from trainer.cli import main


def _states(dataset, n=24):
    val = dataset.with_name(dataset.name.replace(".npz", "-val.npz"))
    return np.load(val)["observations"][::7][:n].astype(np.float32)


@pytest.mark.slow
def test_action_noise_scales_y0_and_one_is_the_papers_stream(tiny_dataset, tiny_checkpoint):
    """Scale 1 reproduces the default decision bit for bit; scale 0 is the refiner's ODE from y0 = 0 at the
    chosen proposal; scale 0.5 lies between (the refinement's flow is not linear, so only roughly halfway)."""
    from trainer.policy import Policy

    obs = _states(tiny_dataset, 1)[0]
    default = Policy.load(tiny_checkpoint)
    default.reset(3)
    reference = default.decide(obs)
    one = Policy.load(tiny_checkpoint, action_noise=1.0)
    one.reset(3)
    assert np.array_equal(one.decide(obs).chunk, reference.chunk)

    zero = Policy.load(tiny_checkpoint, action_noise=0.0)
    zero.reset(3)
    d = zero.decide(obs)
    agent = zero.agent
    o = torch.from_numpy(obs)[None]
    chosen = torch.from_numpy(d.proposals[d.selected].reshape(1, -1))
    with torch.no_grad():
        noise_free = agent.delta * agent.refiner.sample(o, chosen, torch.zeros_like(chosen))
    np.testing.assert_allclose(d.refinement.reshape(1, -1), noise_free.numpy(), atol=1e-6)
    assert np.array_equal(d.proposals, reference.proposals)       # the proposals' draws come first, unchanged
    with pytest.raises(Exception, match="action noise"):
        Policy.load(tiny_checkpoint, action_noise=-1.0)


@pytest.mark.slow
def test_gradient_step_climbs_the_critic_and_eta_zero_is_the_proposal(tiny_dataset, tiny_checkpoint):
    from trainer.policy import Policy
    from trainer.studies.refine_probe import GradientStepPolicy

    base = Policy.load(tiny_checkpoint)
    states = torch.from_numpy(_states(tiny_dataset))
    agent = base.agent
    for eta, climbs in ((0.0, False), (1e-3, True)):
        step = GradientStepPolicy(base, eta)
        gen = torch.Generator().manual_seed(0)
        d = step.agent.act(states, num_proposals=1, generator=gen)
        a = d.proposals[:, 0]
        if not climbs:
            assert torch.equal(d.action, a)
            continue
        with torch.no_grad():
            gain = agent.q_mean(states, d.action) - agent.q_mean(states, a)
        assert (gain > 0).float().mean() > 0.9      # a small step along grad_a Q raises Q nearly everywhere
    step = GradientStepPolicy(base, 1e-3)
    step.reset(0)
    assert step.decide(states[0].numpy()).chunk.shape == (agent.cfg.horizon, agent.action_dim)


@pytest.mark.slow
def test_sign_step_moves_every_entry_by_s_up_the_critic(tiny_dataset, tiny_checkpoint):
    from trainer.policy import Policy
    from trainer.studies.refine_probe import GradientStepPolicy

    base = Policy.load(tiny_checkpoint)
    states = torch.from_numpy(_states(tiny_dataset))
    agent, s = base.agent, 1e-3
    d = GradientStepPolicy(base, s, sign=True).agent.act(states, num_proposals=1,
                                                         generator=torch.Generator().manual_seed(0))
    a = d.proposals[:, 0]
    moved = (d.action - a).abs()
    inside = (a.abs() < 1 - 2 * s)               # entries the clip to the action box cannot touch
    assert torch.allclose(moved[inside], torch.full_like(moved[inside], s), atol=1e-6)
    gradient = agent.q_gradient(agent.critic, states, a)
    assert torch.equal(torch.sign(d.action - a)[inside], gradient.sign()[inside])
    with torch.no_grad():
        gain = agent.q_mean(states, d.action) - agent.q_mean(states, a)
    assert (gain > 0).float().mean() > 0.9


@pytest.mark.slow
def test_refine_probe_reports_trace_mean_field_and_paired_acting_rows(tiny_dataset, tiny_checkpoint, tmp_path):
    out, result = tmp_path / "probe", tmp_path / "probe.json"
    metrics = tiny_checkpoint.parent / "metrics.csv"
    assert main(["refine-probe", "--checkpoint", str(tiny_checkpoint), "--dataset-path", str(tiny_dataset),
                 "--metrics", str(metrics), "--every", "10", "--eta", "0.001", "--sign-step", "0.002",
                 "--action-noise", "0", "--states", "16", "--samples", "4", "--episodes", "1", "--seed", "10000",
                 "--no-progress", "--out", str(out), "--json", str(result)]) == 0
    r = json.loads(result.read_text())
    assert [t["step"] for t in r["trace"]] == [10, 20, 30]
    assert all(t["tau"] > 0 and t["dispersion"] > 0 for t in r["trace"])
    mf = r["mean_field"]
    assert -1 <= mf["cosine"]["mean"] <= 1 and mf["target_norm"]["mean"] > 0 and mf["noise_std"]["mean"] > 0
    assert [a["variant"] for a in r["acting"]] == ["behavior flow alone", "refinement as trained",
                                                   "refinement, noise x0", "a + 0.001 grad Q",
                                                   "a + 0.002 sign(grad Q)"]
    assert r["acting"][1]["vs_trained"]["mean"] == 0
    assert "Learned mean against the tilt's" in (out / "refine_probe.md").read_text()
    # a bad argument is one line and exit 2
    assert main(["refine-probe", "--checkpoint", str(tiny_checkpoint), "--dataset-path", str(tiny_dataset),
                 "--states", "1"]) == 2
