"""The device flag from laptop to GPU: resolution and errors, runs that record their device, resume across
devices, batched evaluation against sequential, and (marked `gpu`, skipped without CUDA) the CUDA paths."""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from conftest import TINY_ENV, tiny_config
from safetensors.torch import load_file

from trainer.cli import main
from trainer.device import Compute, DeviceError, resolve_device
from trainer.evaluation import evaluate
from trainer.policy import Policy
from trainer.train import train

needs_no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")


@pytest.mark.unit
def test_device_names_resolve_and_bad_ones_are_one_line_errors():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("tpu", "cuda:x", "gpu0"):
        with pytest.raises(DeviceError, match="unknown device"):
            resolve_device(bad)
    with pytest.raises(DeviceError, match="--batch must be at least 1"):
        Compute(batch=0)


@pytest.mark.unit
@needs_no_cuda
def test_cuda_without_cuda_says_so():
    for name in ("cuda", "cuda:1"):
        with pytest.raises(DeviceError, match="torch sees no CUDA GPU here") as e:
            resolve_device(name)
        assert "\n" not in str(e.value)


@pytest.mark.slow
@needs_no_cuda
def test_train_on_cuda_without_cuda_fails_in_one_line_and_leaves_no_run(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--env", TINY_ENV, "--dataset-path", str(tiny_dataset), "--out", str(out), "--steps", "2",
            "--device", "cuda", "--agent.hidden", "16"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "torch sees no CUDA GPU" in err[0]
    assert not out.exists()
    assert main(["eval", "--episodes", "1", "--device", "cuda"]) == 2


@pytest.mark.slow
def test_a_run_records_the_device_it_resolved(tiny_dataset, tmp_path):
    train(tiny_config(tiny_dataset, tmp_path / "auto", steps=4, eval_episodes=0), progress=False)
    auto = yaml.safe_load((tmp_path / "auto/config.yaml").read_text())
    assert auto["device"] == ("cuda:0" if torch.cuda.is_available() else "cpu")
    assert main(["train", "--env", TINY_ENV, "--dataset-path", str(tiny_dataset), "--out", str(tmp_path / "cpu"),
                 "--steps", "4", "--device", "cpu", "--no-progress", "--eval_episodes", "0",
                 "--agent.hidden", "32,32", "--agent.num_critics", "2", "--agent.flow_steps", "3"]) == 0
    assert yaml.safe_load((tmp_path / "cpu/config.yaml").read_text())["device"] == "cpu"
    assert json.loads((tmp_path / "cpu/checkpoint/train_state.json").read_text())["device"] == "cpu"


@pytest.mark.slow
def test_resume_from_a_run_saved_on_another_device_continues_reseeded(tiny_dataset, tmp_path, caplog):
    """A run checkpointed on a GPU (its train_state says so) resumes here: weights, optimizer and step carry over,
    the sampler is reseeded from seed and step (a CUDA generator's state cannot seed a CPU one), with a warning."""
    run = tmp_path / "run"
    train(tiny_config(tiny_dataset, run, steps=10, eval_episodes=0), progress=False)
    meta_path = run / "checkpoint/train_state.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "device": "cuda:0"}))
    before = load_file(str(run / "checkpoint/model.safetensors"))
    with caplog.at_level("WARNING", logger="preflow"):
        summary = train(tiny_config(tiny_dataset, run, steps=20, eval_episodes=0, device="cpu"), resume=True,
                        progress=False)
    assert summary["steps"] == 20 and "saved on cuda:0" in caplog.text and "reseeded" in caplog.text
    after = load_file(str(run / "checkpoint/model.safetensors"))
    assert any(not torch.equal(before[k], after[k]) for k in before)   # it trained on from there
    # reseeding is deterministic: the same resume again gives the same weights
    train(tiny_config(tiny_dataset, tmp_path / "again", steps=10, eval_episodes=0), progress=False)
    meta_again = tmp_path / "again/checkpoint/train_state.json"
    meta_again.write_text(json.dumps({**json.loads(meta_again.read_text()), "device": "cuda:0"}))
    train(tiny_config(tiny_dataset, tmp_path / "again", steps=20, eval_episodes=0), resume=True, progress=False)
    again = load_file(str(tmp_path / "again/checkpoint/model.safetensors"))
    assert all(torch.equal(after[k], again[k]) for k in after)


@pytest.mark.slow
def test_batched_evaluation_plays_the_sequential_episodes(tiny_checkpoint):
    """B episodes side by side, one batched decision per tick, each episode with its own stream: the same
    successes, lengths and (to float rounding) returns as one at a time, whatever the batch size."""
    policy = Policy.load(tiny_checkpoint, num_proposals=4)
    seq = evaluate(policy, episodes=5, seed=3, progress=False)
    for batch in (2, 5):
        bat = evaluate(policy, episodes=5, seed=3, progress=False, batch=batch)
        assert bat.successes == seq.successes and bat.mean_episode_length == seq.mean_episode_length
        assert bat.mean_return == pytest.approx(seq.mean_return, abs=1e-6)
    # the chunks themselves: decide_batch's row i is decide's for the same seed, to float rounding
    obs = np.random.default_rng(0).normal(size=(3, policy.obs_dim)).astype(np.float32)
    gens = [torch.Generator().manual_seed(10 + i) for i in range(3)]
    batched = policy.decide_batch(obs, gens)
    for i in range(3):
        policy.reset(10 + i)
        np.testing.assert_allclose(batched[i], policy.decide(obs[i]).chunk, atol=1e-5)
    assert main(["eval", "--checkpoint", str(tiny_checkpoint), "--episodes", "3", "--batch", "3",
                 "--no-progress", "--device", "cpu"]) == 0


# ---- on a CUDA GPU (scripts/gpu_check.sh runs these) ----


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("method", ["preflow", "editor", "qam"])
def test_captured_update_computes_the_eager_update(method):
    """One update replayed from the CUDA graph against one eager update from the same weights, batch and seed."""
    from trainer.agents import METHODS, make_agent
    from trainer.config import TrainConfig, apply_overrides
    from trainer.studies.bench_step import synthetic_batch
    from trainer.update import CapturedUpdate, make_optimizer, update_step

    cfg = apply_overrides(TrainConfig(), {**METHODS[method], "agent.hidden": "64,64", "agent.num_critics": "4"}).agent
    torch.manual_seed(0)
    eager_agent = make_agent(28, 5, cfg).cuda()
    captured_agent = make_agent(28, 5, cfg).cuda()
    captured_agent.load_state_dict(eager_agent.state_dict())
    batch = {k: v.cuda() for k, v in synthetic_batch(28, 25, 64).items()}
    eager_opt, captured_opt = make_optimizer(eager_agent), make_optimizer(captured_agent, capturable=True)
    step = CapturedUpdate(captured_agent, captured_opt, batch)
    for _ in range(2):  # the second update also checks the optimizer state the first left
        torch.manual_seed(1)
        eager_info = update_step(eager_agent, eager_opt, batch)
        torch.manual_seed(1)
        captured_info = step(batch)
    torch.cuda.synchronize()
    for (name, a), b in zip(eager_agent.state_dict().items(), captured_agent.state_dict().values()):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5, msg=name)
    assert float(captured_info["loss/total"]) == pytest.approx(float(eager_info["loss/total"]), rel=1e-4)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_a_non_finite_batch_under_capture_is_caught_before_any_checkpoint():
    from trainer.agents import make_agent
    from trainer.config import AgentConfig
    from trainer.studies.bench_step import synthetic_batch
    from trainer.update import CapturedUpdate, NonFiniteBatchError, make_optimizer

    agent = make_agent(28, 5, AgentConfig(hidden=(32,), num_critics=2)).cuda()
    batch = {k: v.cuda() for k, v in synthetic_batch(28, 25, 16).items()}
    step = CapturedUpdate(agent, make_optimizer(agent, capturable=True), batch)
    step(batch)
    step.check()
    batch["rewards"][3] = float("nan")
    step(batch)
    with pytest.raises(NonFiniteBatchError, match="'rewards' has 1 non-finite"):
        step.check()


def synthetic_data(cfg):
    """Random chunk transitions on the run's device: the trainer's own data path without a simulator, so this
    runs on a GPU machine that has torch but no MuJoCo."""
    from trainer.data.dataset import ChunkSampler
    from trainer.train import TrainingData

    rng = np.random.default_rng(0)
    n = 3000
    arrays = {"observations": rng.normal(size=(n, 28)).astype(np.float32),
              "actions": rng.uniform(-1, 1, size=(n, 5)).astype(np.float32),
              "rewards": -(rng.random(n) < 0.9).astype(np.float32), "masks": np.ones(n, np.float32),
              "terminals": (np.arange(n) % 500 == 499).astype(np.float32)}
    arrays["next_observations"] = np.roll(arrays["observations"], -1, axis=0)
    a = cfg.agent
    return TrainingData(ChunkSampler.from_arrays(arrays, a.horizon, a.discount, device=cfg.device),
                        ChunkSampler.from_arrays(arrays, a.horizon, a.discount, device=cfg.device),
                        28, 5, n, "synthetic")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_train_on_cuda_then_decide_and_resume_on_the_cpu(tmp_path):
    """Captured updates on the GPU, a checkpoint that decides alike on the CPU (the same noise: the policy's
    stream lives on the CPU), and --resume of the GPU run on the CPU."""
    from trainer.config import build_config

    def cfg(steps, device):
        return build_config(TINY_ENV, overrides={"agent.hidden": "64,64", "agent.num_critics": "2",
                                                 "agent.num_proposals": "4", "out": str(tmp_path / "run"),
                                                 "steps": str(steps), "eval_episodes": "0", "log_interval": "10",
                                                 "save_interval": "20", "device": device})

    train(cfg(40, "cuda"), progress=False, data_source=synthetic_data)
    assert yaml.safe_load((tmp_path / "run/config.yaml").read_text())["device"] == "cuda:0"
    metrics = (tmp_path / "run/metrics.csv").read_text().splitlines()
    assert len(metrics) == 5 and "nan" not in "".join(metrics).lower()
    obs = np.random.default_rng(1).normal(size=28).astype(np.float32)
    chunks = []
    for device in ("cpu", "cuda"):
        policy = Policy.load(tmp_path / "run/checkpoint", device)
        policy.reset(5)
        chunks.append(policy.decide(obs).chunk)
    np.testing.assert_allclose(chunks[0], chunks[1], atol=1e-4)
    assert train(cfg(60, "cpu"), resume=True, progress=False, data_source=synthetic_data)["steps"] == 60


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.skipif(importlib.util.find_spec("ogbench") is None,
                    reason="needs MuJoCo and OGBench (gpu_check.sh --wheels)")
def test_batched_evaluation_on_cuda_plays_the_cpus_episodes(tiny_checkpoint):
    cpu = evaluate(Policy.load(tiny_checkpoint, "cpu", num_proposals=4), episodes=4, seed=0, progress=False)
    gpu = evaluate(Policy.load(tiny_checkpoint, "cuda", num_proposals=4), episodes=4, seed=0, progress=False,
                   batch=4)
    assert cpu.successes == gpu.successes and cpu.mean_episode_length == gpu.mean_episode_length


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_the_toy_runs_on_cuda(tmp_path):
    assert main(["toy", "--method", "flow", "--steps", "20", "--eval-samples", "200", "--out", str(tmp_path / "toy"),
                 "--device", "cuda"]) == 0
    assert (tmp_path / "toy/samples.npz").exists()


@pytest.mark.unit
def test_a_sweep_gives_gpu_trials_a_cuda_device_and_refuses_gpus_it_lacks():
    from trainer.errors import ConfigError
    from trainer.studies.sweep import check_gpus, train_command, with_device

    assert with_device({"seed": "0"}, 0.5) == {"device": "cuda", "seed": "0"}
    assert with_device({"seed": "0", "device": "cuda:1"}, 1) == {"device": "cuda:1", "seed": "0"}
    assert with_device({"seed": "0"}, 0) == {"seed": "0"}
    assert "--device=cuda" in train_command(with_device({"seed": "0"}, 1), Path("/nonexistent"))
    check_gpus(0, 0)
    check_gpus(0.5, 1)
    with pytest.raises(ConfigError, match="Ray sees 0 GPU"):
        check_gpus(1, 0)
