"""Compute precision (trainer/precision.py), the erf-GELU option and the batched update samples.

bf16 needs AMX / AVX512-BF16 (or a GPU); tests that compute in bf16 are skipped where it is missing,
and the refusal to run bf16 there is tested instead."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from trainer.agents import make_agent
from trainer.config import AgentConfig
from trainer.networks import MLP, CriticEnsemble, VelocityField, linear_gelu
from trainer.precision import PrecisionError, bf16_supported, compute_precision, gradient_cosines, resolve_precision
from trainer.studies.bench_step import synthetic_batch
from trainer.update import make_optimizer, update_step

needs_bf16 = pytest.mark.skipif(not bf16_supported("cpu"), reason="this CPU has no bf16 matmul kernels")


def _cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.nn.functional.cosine_similarity(a.flatten(), b.flatten(), dim=0))


def test_resolve_precision_names_the_choices():
    assert resolve_precision("fp32") == "fp32"
    assert resolve_precision("auto") in ("fp32", "bf16")
    with pytest.raises(PrecisionError, match="fp32, bf16, auto"):
        resolve_precision("fp16")
    with pytest.raises(ValueError, match="precision must be one of"):
        AgentConfig(precision="half")


def test_bf16_refused_where_unsupported_and_auto_falls_back(monkeypatch):
    import trainer.precision as precision

    monkeypatch.setattr(precision, "bf16_supported", lambda device="cpu": False)
    with pytest.raises(PrecisionError, match="not supported .* choose fp32 or auto"):
        precision.resolve_precision("bf16")
    assert precision.resolve_precision("auto") == "fp32"


def test_recorded_bf16_is_a_preference_where_unsupported(monkeypatch, caplog):
    """A config file's or checkpoint's bf16 runs in fp32 on a CPU without bf16 kernels, with one warning; the
    environment switch makes any machine such a CPU, so this runs where CI has AMX too."""
    import logging

    import trainer.precision as precision

    monkeypatch.setenv(precision.NO_BF16_ENV, "1")
    assert not precision.bf16_supported("cpu")
    with caplog.at_level(logging.WARNING, logger="preflow"):
        assert precision.preferred_precision("bf16", source="checkpoint X") == "fp32"
    assert len(caplog.records) == 1 and "checkpoint X asks for bf16" in caplog.records[0].getMessage()
    caplog.clear()
    assert precision.preferred_precision("fp32") == "fp32" and precision.preferred_precision("auto") == "fp32"
    assert not caplog.records  # nothing to say when nothing falls back
    with pytest.raises(PrecisionError, match="not supported"):
        precision.resolve_precision("bf16")  # an explicit request stays a requirement


@pytest.mark.slow
def test_bf16_checkpoint_fine_tunes_in_fp32_where_unsupported(tiny_dataset, tmp_path):
    """The path a user without AMX hits: a checkpoint that records bf16 (as the shipped ones do) fine-tunes in
    fp32 with one warning line, its new config records fp32; `--precision bf16` on the command line is refused."""
    base = [sys.executable, "-m", "trainer.cli", "train", "--dataset-path", str(tiny_dataset), "--no-progress",
            "--eval_episodes", "0", "--threads", "1"]
    tiny = ["--agent.hidden", "16,16", "--agent.num_critics", "2", "--agent.flow_steps", "2"]
    env = {**os.environ, "PREFLOW_NO_BF16": "1"}
    first = tmp_path / "first"
    r = subprocess.run([*base, "--out", str(first), "--steps", "2", *tiny], capture_output=True, text=True,
                       timeout=600, env={**os.environ})
    assert r.returncode == 0, r.stderr[-2000:]
    config_path = first / "checkpoint" / "config.json"
    config = json.loads(config_path.read_text())
    config["agent"]["precision"] = "bf16"  # what a checkpoint trained on an AMX CPU records
    config_path.write_text(json.dumps(config))
    out = tmp_path / "ft"
    r = subprocess.run([*base, "--checkpoint", str(first / "checkpoint"), "--out", str(out), "--steps", "2"],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    warnings = [line for line in r.stderr.splitlines() if "asks for bf16" in line]
    assert len(warnings) == 1 and "running in fp32" in warnings[0]
    assert "precision: fp32" in (out / "config.yaml").read_text()
    assert json.loads((out / "checkpoint" / "config.json").read_text())["agent"]["precision"] == "fp32"
    r = subprocess.run([*base, "--checkpoint", str(first / "checkpoint"), "--out", str(tmp_path / "no"),
                        "--steps", "2", "--precision", "bf16"], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 2 and "precision 'bf16' is not supported" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "no").exists()


@needs_bf16
def test_output_layers_stay_fp32_under_bf16():
    torch.manual_seed(0)
    mlp, ens = MLP(12, (32, 32), 3), CriticEnsemble(3, 6, 6, (32, 32))
    x = torch.randn(40, 12)
    with compute_precision("bf16"):
        assert mlp(x).dtype == torch.float32
        assert ens(x[:, :6], x[:, 6:]).dtype == torch.float32
        hidden = linear_gelu(x, mlp.layers[0])
    assert hidden.dtype == torch.bfloat16  # hidden layers do run in bf16


@needs_bf16
@pytest.mark.parametrize("activation", ["gelu_tanh", "gelu"])
@pytest.mark.parametrize("rows", [7, 40])  # 40: the bf16 oneDNN fused linear + GELU path
def test_bf16_rollout_agrees_with_fp32(rows, activation):
    torch.manual_seed(1)
    field = VelocityField(6, 5, (64, 64, 64), activation=activation)
    for p in field.parameters():
        p.data.normal_(0, 0.2)
    cond, x0 = torch.randn(rows, 6), torch.randn(rows, 5)
    with torch.no_grad():
        fp32 = field.rollout(cond, x0, 10)
        with compute_precision("bf16"):
            bf16 = field.rollout(cond, x0, 10)
    assert bf16.dtype == torch.float32
    assert (bf16 - fp32).abs().max() < 0.05 * fp32.abs().max()
    assert _cosine(bf16, fp32) > 0.999


@needs_bf16
@pytest.mark.parametrize("method", ["preflow", "qam"])
def test_bf16_gradients_agree_with_fp32_per_module(method):
    """The same update's gradients at both precisions: per-module cosine similarity."""
    cfg = AgentConfig(method=method, hidden=(64, 64), num_critics=3, flow_steps=4, horizon=2)
    torch.manual_seed(2)
    agent = make_agent(8, 3, cfg)
    cosines = gradient_cosines(agent, synthetic_batch(8, 6, 128), seed=3)  # same noise at both precisions
    assert set(cosines) >= {"critic", "behavior"}
    for name, cosine in cosines.items():
        assert cosine > 0.98, name


@needs_bf16
def test_bf16_keeps_the_critic_ranking_of_proposals():
    """Selection ranks K proposals by Q; bf16 hidden layers with an fp32 head must keep the argmax."""
    torch.manual_seed(4)
    critic = CriticEnsemble(4, 10, 6, (128, 128))
    obs = torch.randn(64, 1, 10).expand(64, 16, 10).reshape(-1, 10)
    actions = torch.randn(64 * 16, 6)
    with torch.no_grad():
        q32 = critic(obs, actions).mean(0).view(64, 16)
        with compute_precision("bf16"):
            q16 = critic(obs, actions).mean(0).view(64, 16)
    assert (q32.argmax(1) == q16.argmax(1)).float().mean() >= 0.9


B, D = 24, 6  # the batch and the chunk size (horizon 2 x action 3) of `_update_samples`


def _update_samples(**agent_knobs):
    """A small PReFlow agent whose refiner does something (its last layer starts at zero), a batch, its
    `update_samples`, and the noise those samples were drawn from."""
    cfg = AgentConfig(hidden=(32, 32), num_critics=2, flow_steps=3, horizon=2, **agent_knobs)
    torch.manual_seed(5)
    agent = make_agent(6, 3, cfg)
    for p in agent.refiner.parameters():
        p.data.normal_(0, 0.2)
    batch = synthetic_batch(6, 6, B)
    torch.manual_seed(6)
    samples = agent.update_samples(batch)
    torch.manual_seed(6)  # the same draws again: the proposals' noise, then the refinement's, both at 2B rows
    return agent, batch, samples, torch.randn(2 * B, D), torch.randn(2 * B, D)


@pytest.mark.parametrize("refinement", ["flow", "gaussian", "none"])
def test_batched_update_samples_equal_separate_draws(refinement):
    """PReFlow draws the TD target's action at s' and the refinement's proposal/endpoint at s in one
    rollout at twice the batch; it must equal the two separate computations on the same noise."""
    agent, batch, samples, noise_a, noise_y = _update_samples(refinement=refinement)
    with torch.no_grad():
        for rows, states in ((slice(0, B), batch["next_observations"]), (slice(B, 2 * B), batch["observations"])):
            proposal = agent.propose(states, noise_a[rows])
            y1 = agent.refiner.sample(states, proposal, noise_y[rows])
            if rows.start == 0:
                assert torch.allclose(samples["next_actions"], agent.clip(proposal + agent.delta * y1), atol=1e-6)
            else:
                assert torch.allclose(samples["proposals"], proposal, atol=1e-6)
                assert torch.allclose(samples["endpoints"], y1, atol=1e-6)
    # the critic loss given these next actions is the loss the plain path computes from them
    loss, _ = agent.critic_loss(batch, samples["next_actions"])
    assert torch.isfinite(loss)


def test_action_noise_zero_makes_only_the_td_targets_refinement_noiseless():
    """`agent.action_noise 0` (the screen's preflow-noise0): the TD target's next action is refined from y0 = 0,
    while the refinement's own training endpoints at s keep y0 ~ N(0, I)."""
    agent, batch, samples, noise_a, noise_y = _update_samples(action_noise=0.0)
    with torch.no_grad():
        proposal = agent.propose(batch["next_observations"], noise_a[:B])
        y1 = agent.refiner.sample(batch["next_observations"], proposal, torch.zeros(B, D))
        endpoints = agent.refiner.sample(batch["observations"], agent.propose(batch["observations"], noise_a[B:]),
                                         noise_y[B:])
    assert torch.allclose(samples["next_actions"], agent.clip(proposal + agent.delta * y1), atol=1e-6)
    assert torch.allclose(samples["endpoints"], endpoints, atol=1e-6)


def test_activation_option_builds_and_differs_only_slightly():
    torch.manual_seed(7)
    tanh_net = MLP(4, (16,), 2)
    erf_net = MLP(4, (16,), 2, activation="gelu")
    erf_net.load_state_dict(tanh_net.state_dict())
    x = torch.randn(20, 4)
    assert not torch.equal(tanh_net(x), erf_net(x))
    assert torch.allclose(tanh_net(x), erf_net(x), atol=0.02)
    with pytest.raises(ValueError, match="activation must be one of"):
        AgentConfig(activation="relu")


@pytest.mark.slow
@needs_bf16
def test_precision_round_trips_through_config_and_checkpoint(tiny_dataset, tmp_path):
    from trainer.checkpoint import load_checkpoint
    from trainer.policy import Policy

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "trainer.cli", "train", "--dataset-path", str(tiny_dataset), "--out", str(out),
           "--steps", "4", "--precision", "bf16", "--no-progress", "--eval_episodes", "0", "--threads", "1",
           "--agent.hidden", "16,16", "--agent.num_critics", "2", "--agent.flow_steps", "2",
           "--agent.activation", "gelu"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    config = json.loads((out / "checkpoint" / "config.json").read_text())
    assert config["agent"]["precision"] == "bf16" and config["agent"]["activation"] == "gelu"
    assert "precision: bf16" in (out / "config.yaml").read_text()
    agent, _ = load_checkpoint(out / "checkpoint")
    assert agent.cfg.precision == "bf16"
    assert next(agent.parameters()).dtype == torch.float32  # checkpoints stay fp32
    assert Policy(agent, config).precision == "fp32"  # decisions default to fp32
    assert Policy(agent, config, precision="bf16").precision == "bf16"


@pytest.mark.slow
def test_unknown_precision_is_a_one_line_error(tiny_dataset, tmp_path):
    r = subprocess.run([sys.executable, "-m", "trainer.cli", "train", "--dataset-path", str(tiny_dataset),
                        "--out", str(tmp_path / "r"), "--steps", "1", "--agent.precision", "fp8"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    assert "unknown precision 'fp8'; choose one of fp32, bf16, auto" in r.stderr
    assert "Traceback" not in r.stderr


@needs_bf16
def test_bf16_training_step_is_finite_and_learns_the_same_direction():
    cfg = AgentConfig(hidden=(32, 32), num_critics=2, flow_steps=3, horizon=2, precision="bf16")
    torch.manual_seed(8)
    agent = make_agent(6, 3, cfg)
    opt = make_optimizer(agent)
    batch = synthetic_batch(6, 6, 64)
    losses = [float(update_step(agent, opt, batch)["critic/loss"]) for _ in range(30)]
    assert all(torch.isfinite(torch.tensor(losses)))
    assert losses[-1] < losses[0]


@pytest.mark.slow
def test_compare_runs_overlays_two_runs(tiny_dataset, tmp_path):
    from conftest import tiny_config

    from trainer.studies.compare_runs import compare
    from trainer.train import train

    for name in ("fp32", "gelu"):
        train(tiny_config(tiny_dataset, tmp_path / name, **({"agent.activation": "gelu"} if name == "gelu" else {})),
              progress=False)
    result = compare([tmp_path / "fp32", tmp_path / "gelu"], tmp_path / "cmp")
    assert (tmp_path / "cmp" / "losses.png").stat().st_size > 10_000
    assert "| fp32 | 30 |" in result["table"] and "| gelu | 30 |" in result["table"]


def test_machine_info_names_the_kernels_that_decide_rounding():
    from trainer.machine import describe, machine_info, same_kernels

    here = machine_info(1)
    assert here["cpu_model"] and here["torch"] == torch.__version__ and here["threads"] == 1
    assert here["bf16_kernels"] == bf16_supported("cpu") and set(here["isa"]) <= {
        "avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_tile"}
    assert same_kernels(here, dict(here)) and not same_kernels(here, None)
    assert not same_kernels(here, {**here, "isa": [*here["isa"], "amx_bf16"]})
    assert not same_kernels(here, {**here, "torch": "2.0.0"}) and not same_kernels(here, {**here, "threads": 2})
    assert here["cpu_model"] in describe(here) and "1 thread)" in describe(here)
