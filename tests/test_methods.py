"""Baselines and online fine-tuning: QAM's lean adjoint vs brute force, every --method end to end,
the online loop with a resume."""
import json

import numpy as np
import pytest
import torch
from conftest import tiny_config

from trainer.agents import METHODS
from trainer.agents.qam import qam_adjoint_targets
from trainer.checkpoint import load_checkpoint, load_train_state
from trainer.errors import ConfigError
from trainer.networks import MLP
from trainer.train import train

F64 = torch.float64


def test_lean_adjoint_matches_brute_force_jacobian_products():
    """lambda_i from QAM's VJP recursion == (prod_{j>=i} (I + h J_j))^T lambda_T with full autograd
    Jacobians of the reference drift 2 f(x, t+h) - x/(t+h) at the stored SDE states."""
    torch.manual_seed(0)
    D, T, B, tau = 3, 6, 2, 0.7
    net = MLP(D + 1, (16,), D).double()
    base = lambda x, t: net(torch.cat([x, t.expand(x.shape[0], 1).to(x)], -1))  # noqa: E731
    fast = lambda x, t: 0.5 * base(x, t)  # noqa: E731
    w = torch.randn(D, dtype=F64)
    grad_fn = lambda x: torch.stack([w * torch.cos(xi @ w) for xi in x])  # grad of Q(x) = sin(w . x)  # noqa: E731
    xs, ts, adjs = qam_adjoint_targets(fast, base, torch.randn(B, D, dtype=F64), T, grad_fn, tau)
    h = 1.0 / T
    # reconstruct x_T from the last deterministic step, as the rollout does
    x_T = xs[-1] + h * base(xs[-1], torch.full((1, 1), (T - 1) * h, dtype=F64))
    for b in range(B):
        lam = -tau * grad_fn(x_T[b:b + 1])[0]
        for i in reversed(range(T)):
            t = torch.tensor([[i * h + h]], dtype=F64)
            drift = lambda x: 2 * base(x[None], t)[0] - x / t[0, 0]  # noqa: E731
            J = torch.autograd.functional.jacobian(drift, xs[i, b])
            lam = lam + h * J.T @ lam
            assert torch.allclose(adjs[i, b], lam, atol=1e-10), (i, b)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_trains_checkpoints_and_evaluates(tiny_dataset, tmp_path, method):
    overrides = {k: v for k, v in METHODS[method].items()}
    summary = train(tiny_config(tiny_dataset, tmp_path, steps=6, eval_interval=6, log_interval=3,
                                save_interval=6, **overrides), progress=False)
    assert summary["final_eval"]["step"] == 6
    agent, cfg = load_checkpoint(tmp_path / "checkpoint")
    assert cfg["method"] == overrides["agent.method"]
    d = agent.act(torch.zeros(3, 28), num_proposals=2)
    assert d.action.shape == (3, 25) and d.action.abs().max() <= 1


def test_fedit_edit_scale_is_its_delta_at_action_time(tiny_dataset, tmp_path):
    """`Policy(delta=...)` bounds FEdit's edit as it bounds PReFlow's refinement: 0 leaves the chosen behavior
    proposal as it is (the behavior flow alone), the trained scale edits it by at most that much per entry."""
    from trainer.policy import Policy

    train(tiny_config(tiny_dataset, tmp_path, steps=4, eval_interval=4, save_interval=4, eval_episodes=0,
                      **{"agent.method": "editor", "agent.edit_scale": 0.2, "agent.num_proposals": 1}),
          progress=False)
    obs = np.zeros(28, dtype=np.float32)
    edited = Policy.load(tmp_path / "checkpoint")
    assert edited.delta == pytest.approx(0.2)
    d = edited.decide(obs)
    edit = d.chunk - d.proposals[d.selected]
    assert 0 < np.abs(edit).max() <= 0.2 + 1e-6
    alone = Policy.load(tmp_path / "checkpoint", delta=0.0).decide(obs)
    assert np.array_equal(alone.chunk, alone.proposals[alone.selected]) and not alone.refinement.any()
    with pytest.raises(ConfigError, match="edit scale must be >= 0"):
        Policy.load(tmp_path / "checkpoint", delta=-0.1)


def test_fedit_at_k_above_one_keeps_the_best_edited_chunk_as_qam_does(tiny_dataset, tmp_path):
    """editor_selection edited (QAM's best_of_n): every proposal is edited and the chunk sent is the edited one the
    critic rates highest; proposals (the older rule): the best proposal by Q, then its edit."""
    train(tiny_config(tiny_dataset, tmp_path, steps=4, eval_interval=4, save_interval=4, eval_episodes=0,
                      **{"agent.method": "editor", "agent.edit_scale": 0.2, "agent.num_proposals": 4}),
          progress=False)
    agent, _ = load_checkpoint(tmp_path / "checkpoint")
    obs = torch.randn(6, 28, generator=torch.Generator().manual_seed(0))
    assert agent.cfg.editor_selection == "edited"
    d = agent.act(obs, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        q_sent = agent.q_mean(obs, d.action)
    torch.testing.assert_close(q_sent, d.q_values.max(1).values)         # the best of the edited chunks
    assert torch.equal(d.selected, d.q_values.argmax(1))
    assert (d.action - d.proposals[torch.arange(6), d.selected]).abs().max() <= 0.2 + 1e-6
    agent.cfg.editor_selection = "proposals"
    p = agent.act(obs, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        q_base = agent.q_mean(obs.repeat_interleave(4, 0), p.proposals.reshape(24, -1)).view(6, 4)
    torch.testing.assert_close(p.q_values, q_base)                          # ranked before the edit
    with pytest.raises(ConfigError, match="editor_selection must be one of"):
        tiny_config(tiny_dataset, tmp_path, **{"agent.editor_selection": "after"})


def test_online_finetuning_with_resume(tiny_dataset, tmp_path):
    """Offline 10 steps, online 120 env steps with updates after 40, killed at 60 and resumed."""
    common = dict(steps=10, eval_interval=60, log_interval=20, save_interval=60, online_warmup=40,
                  eval_episodes=1)
    train(tiny_config(tiny_dataset, tmp_path, online_steps=60, **common), progress=False)
    state = load_train_state(tmp_path / "checkpoint")
    assert state["meta"]["env_steps"] == 60 and state["meta"]["phase"] == "online"
    assert state["meta"]["step"] == 10 + 20                           # UTD 1 after the warm-up
    assert state["tensors"]["replay.observations"].shape == (60, 28)  # the online part is saved
    summary = train(tiny_config(tiny_dataset, tmp_path, online_steps=120, **common), resume=True, progress=False)
    assert summary["env_steps"] == 120 and summary["steps"] == 10 + 80
    state = load_train_state(tmp_path / "checkpoint")
    assert state["tensors"]["replay.observations"].shape == (120, 28)
    masks, terminals = state["tensors"]["replay.masks"], state["tensors"]["replay.terminals"]
    # 120 online steps are shorter than one 200-step episode of the tiny (never-succeeding) policy: no
    # episode ended, so nothing is terminal and every transition bootstraps.
    assert terminals.sum() == 0 and bool((masks == 1.0).all())
    import csv
    with open(tmp_path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    online = [r for r in rows if r["phase"] == "online"]
    assert online and all(float(r["time/env_steps_per_s"]) > 0 for r in online)  # the new column is kept
    assert all(r["time/env_steps_per_s"] == "" for r in rows if r["phase"] == "offline")
    evals = (tmp_path / "eval.csv").read_text()
    assert "online" in evals and "offline" in evals
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["method"] == "preflow"
    # two segments, each recorded; the training time adds up over both, not only the resumed one
    segments = [json.loads(line) for line in (tmp_path / "segments.jsonl").read_text().splitlines()]
    assert [(s["step"], s["env_steps"]) for s in segments] == [(0, 0), (30, 60)]
    assert all(s["precision"] in ("fp32", "bf16") and s["machine"]["cpu_model"] for s in segments)
    assert summary["train_seconds"] > summary["wall_time_s"] > 0
    assert state["meta"]["train_seconds"] > 0


def test_a_finished_offline_only_run_resumes_into_the_online_phase(tiny_dataset, tmp_path):
    """A screening trial (offline only, finished) goes online with --resume and more online steps: the comparison
    rerun's seed 0 (scripts/cube_double_rerun.sh) continues it instead of training its offline phase again."""
    common = dict(steps=10, eval_interval=40, log_interval=10, save_interval=10, online_warmup=20, eval_episodes=1)
    first = train(tiny_config(tiny_dataset, tmp_path, online_steps=0, **common), progress=False)
    assert (first["steps"], first["env_steps"]) == (10, 0)
    summary = train(tiny_config(tiny_dataset, tmp_path, online_steps=40, **common), resume=True, progress=False)
    assert (summary["steps"], summary["env_steps"]) == (10 + 20, 40)
    segments = [json.loads(line) for line in (tmp_path / "segments.jsonl").read_text().splitlines()]
    assert [(s["step"], s["env_steps"]) for s in segments] == [(0, 0), (10, 0)]


def test_online_share_and_fractional_utd(tiny_dataset, tmp_path):
    """utd 0.25 takes one update every 4 env steps after the warm-up; online_share draws that fraction of
    each batch from the online rows, and no sampled chunk crosses the offline/online boundary."""
    cfg = tiny_config(tiny_dataset, tmp_path, steps=4, online_steps=80, online_warmup=40, utd=0.25,
                      online_share=0.5, eval_episodes=0, log_interval=20, save_interval=80)
    summary = train(cfg, progress=False)
    assert summary["steps"] == 4 + 10
    from trainer.data.dataset import ChunkSampler
    n, h = 30, 5
    arrays = {k: torch.zeros(n, *((28,) if "observations" in k else (5,) if k == "actions" else ())).numpy()
              for k in ("observations", "actions", "rewards", "masks", "terminals", "next_observations")}
    arrays["observations"][:, 0] = range(n)
    sampler = ChunkSampler.from_arrays(arrays, h, 0.99)
    batch = sampler.sample_split(1000, 20, 0.25, torch.Generator().manual_seed(0))
    first = batch["observations"][:, 0]
    assert int((first >= 20).sum()) == 250                       # the fixed share from the online rows
    assert bool(((first <= 20 - h) | (first >= 20)).all())       # offline chunks end before the split
    with pytest.raises(ValueError, match="need at least"):
        sampler.sample_split(8, 28, 0.5)
