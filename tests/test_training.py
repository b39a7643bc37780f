"""End to end: train -> checkpoint -> reload -> eval, resume after a kill, the CLI."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import TINY_AGENT, TINY_ENV, tiny_config
from safetensors.torch import load_file

from trainer import run_lock
from trainer.checkpoint import load_checkpoint
from trainer.errors import ConfigError
from trainer.evaluation import evaluate
from trainer.policy import Policy
from trainer.train import train


def test_train_checkpoint_reload_eval(tiny_dataset, tmp_path):
    summary = train(tiny_config(tiny_dataset, tmp_path), progress=False)
    ckpt = tmp_path / "checkpoint"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["schema_version"] == 1 and cfg["step"] == 30 and cfg["obs_dim"] == 28 and cfg["horizon"] == 5
    assert (tmp_path / "metrics.csv").read_text().count("\n") == 4     # header + steps 10, 20, 30
    assert "success" in (tmp_path / "eval.csv").read_text()
    assert summary["final_eval"]["step"] == 30
    policy = Policy.load(ckpt)
    a = evaluate(policy, episodes=2, seed=7, progress=False)
    b = evaluate(Policy.load(ckpt), episodes=2, seed=7, progress=False)
    assert a.mean_episode_length == b.mean_episode_length and a.mean_return == b.mean_return  # seeded
    d = policy.decide(np.zeros(28, np.float32))
    assert d.chunk.shape == (5, 5) and np.abs(d.chunk).max() <= 1.0


def test_resume_continues_exactly(tiny_dataset, tmp_path):
    """30 steps straight == 10 steps, stop, resume to 30 (bit-for-bit weights)."""
    train(tiny_config(tiny_dataset, tmp_path / "full", eval_episodes=0), progress=False)
    train(tiny_config(tiny_dataset, tmp_path / "split", eval_episodes=0, steps=10), progress=False)
    train(tiny_config(tiny_dataset, tmp_path / "split", eval_episodes=0), resume=True, progress=False)
    full = load_file(str(tmp_path / "full/checkpoint/model.safetensors"))
    split = load_file(str(tmp_path / "split/checkpoint/model.safetensors"))
    assert full.keys() == split.keys()
    for k in full:
        assert torch.equal(full[k], split[k]), k
    rows = (tmp_path / "split/metrics.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["10", "20", "30"]


def test_resume_with_other_networks_is_a_clear_error_and_keeps_the_run(tiny_dataset, tmp_path):
    train(tiny_config(tiny_dataset, tmp_path, eval_episodes=0, steps=10), progress=False)
    before = {p.name: p.read_bytes() for p in [tmp_path / "config.yaml", *(tmp_path / "checkpoint").iterdir()]}
    other = tiny_config(tiny_dataset, tmp_path, eval_episodes=0, steps=20, **{"agent.method": "qam"})
    wrong = "--resume .*changes the networks .*method 'qam' vs the checkpoint's 'preflow'"
    with pytest.raises(ConfigError, match=wrong):
        train(other, resume=True, progress=False)
    assert {p.name: p.read_bytes() for p in [tmp_path / "config.yaml", *(tmp_path / "checkpoint").iterdir()]} == before


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "preflow_ros.cli", *args], capture_output=True, text=True,
                          timeout=300, **kw)


def test_killed_run_resumes_from_last_checkpoint_and_no_second_trainer_joins_it(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    args = ["train", "--env", TINY_ENV, "--dataset-path", str(tiny_dataset), "--out", str(out), "--steps", "100000",
            "--no-progress", "--eval_episodes", "0", "--save_interval", "20", "--log_interval", "20", "--threads", "1"]
    args += [f"--{k}={v}" for k, v in TINY_AGENT.items()]
    proc = subprocess.Popen([sys.executable, "-m", "preflow_ros.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "checkpoint" / "config.json").exists():
        time.sleep(0.2)
    time.sleep(1.0)
    # A second trainer on the running directory (a sweep started twice) stops at once and names the first.
    second = _cli(*args, "--resume")
    assert second.returncode != 0 and f'"pid": {proc.pid}' in second.stderr, second.stderr
    assert proc.poll() is None and run_lock.busy(out)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not run_lock.busy(out)  # the kernel dropped the killed trainer's lock: --resume may start
    step = json.loads((out / "checkpoint" / "config.json").read_text())["step"]
    assert step >= 20 and step % 20 == 0
    load_checkpoint(out / "checkpoint")  # the checkpoint survived the kill intact
    resumed = _cli(*[a if a != "100000" else str(step + 20) for a in args], "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((out / "checkpoint" / "config.json").read_text())["step"] == step + 20


def test_cli_eval_json(tiny_checkpoint, tmp_path):
    out = tmp_path / "eval.json"
    r = _cli("eval", "--checkpoint", str(tiny_checkpoint), "--episodes", "2", "--seed", "1", "--json", str(out),
             "--no-progress")
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    assert result["episodes"] == 2 and 0.0 <= result["success_rate"] <= 1.0
    lo, hi = result["success_ci95"]
    assert lo <= result["success_rate"] <= hi
    assert "success" in r.stdout and "95% CI" in r.stdout


def test_embedded_policy_loads_with_no_arguments():
    policy = Policy.load()
    assert policy.env == "cube-single-play-singletask-task1-v0"
    assert sum(f.stat().st_size for f in policy_dir_files()) < 20 * 2 ** 20


def policy_dir_files():
    from trainer.policy import EMBEDDED_POLICY
    return list(EMBEDDED_POLICY.iterdir())


@pytest.mark.parametrize("refinement", ["gaussian", "none"])
def test_ablation_variants_train(tiny_dataset, tmp_path, refinement):
    summary = train(tiny_config(tiny_dataset, tmp_path, steps=10, eval_interval=10,
                                **{"agent.refinement": refinement}), progress=False)
    assert summary["final_eval"]["step"] == 10
    agent, cfg = load_checkpoint(tmp_path / "checkpoint")
    assert cfg["refinement"] == refinement
