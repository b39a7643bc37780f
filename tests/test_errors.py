"""Bad input gets one clear error line (exit 2), never a traceback from inside torch or ogbench."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from trainer.checkpoint import CheckpointError, load_checkpoint
from trainer.data.dataset import DatasetError, load_task_datasets
from trainer.envs import UnknownEnvError, parse_env_name
from trainer.update import NonFiniteBatchError, check_finite


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "preflow_ros.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_unknown_env_lists_valid_names():
    with pytest.raises(UnknownEnvError) as e:
        parse_env_name("cube-singel-play-singletask-task1-v0")
    assert "cube-single-play-singletask-task1-v0" in str(e.value)
    r = _cli("eval", "--env", "not-an-env", "--episodes", "1")
    assert r.returncode == 2 and "unknown env" in r.stderr and "Traceback" not in r.stderr


def test_missing_dataset_says_how_to_make_one(tmp_path):
    with pytest.raises(DatasetError, match="preflow data generate"):
        load_task_datasets("cube-single-play-singletask-task1-v0", dataset_path=str(tmp_path / "nope.npz"))
    r = _cli("train", "--dataset-path", str(tmp_path / "nope.npz"), "--steps", "1")
    assert r.returncode == 2 and "not found" in r.stderr and "Traceback" not in r.stderr


def test_truncated_dataset(tiny_dataset, tmp_path):
    bad = tmp_path / "cube-single-play-v0.npz"
    data = tiny_dataset.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    shutil.copy(tiny_dataset.with_name("cube-single-play-v0-val.npz"), tmp_path)
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        load_task_datasets("cube-single-play-singletask-task1-v0", dataset_path=str(bad))


def test_missing_val_file(tiny_dataset, tmp_path):
    lone = tmp_path / "cube-single-play-v0.npz"
    shutil.copy(tiny_dataset, lone)
    with pytest.raises(DatasetError, match="-val.npz"):
        load_task_datasets("cube-single-play-singletask-task1-v0", dataset_path=str(lone))


def _copy_ckpt(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_corrupted_checkpoint_weights(tiny_checkpoint, tmp_path):
    ckpt = _copy_ckpt(tiny_checkpoint, tmp_path / "c")
    weights = ckpt / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(ckpt)
    r = _cli("eval", "--checkpoint", str(ckpt), "--episodes", "1")
    assert r.returncode == 2 and "corrupt" in r.stderr and "Traceback" not in r.stderr


def test_mismatched_checkpoint_config(tiny_checkpoint, tmp_path):
    ckpt = _copy_ckpt(tiny_checkpoint, tmp_path / "c")
    cfg = json.loads((ckpt / "config.json").read_text())
    cfg["agent"]["hidden"] = [64, 64]
    (ckpt / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="shape mismatches"):
        load_checkpoint(ckpt)


def test_wrong_schema_version_and_not_a_checkpoint(tiny_checkpoint, tmp_path):
    ckpt = _copy_ckpt(tiny_checkpoint, tmp_path / "c")
    cfg = json.loads((ckpt / "config.json").read_text())
    cfg["schema_version"] = 99
    (ckpt / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="schema version 99"):
        load_checkpoint(ckpt)
    with pytest.raises(CheckpointError, match="no config.json"):
        load_checkpoint(tmp_path)


def test_nan_in_batch_is_reported_by_field():
    batch = {"observations": torch.zeros(4, 3), "rewards": torch.tensor([0.0, float("nan"), 0.0, 0.0])}
    with pytest.raises(NonFiniteBatchError, match="'rewards' has 1 non-finite"):
        check_finite(batch)


def test_nan_in_dataset_stops_training_with_clear_error(tiny_dataset, tmp_path):
    from conftest import tiny_config

    from trainer.train import train

    with np.load(tiny_dataset) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["observations"][:, :] = np.nan
    np.savez(tmp_path / "cube-single-play-v0.npz", **arrays)
    shutil.copy(tiny_dataset.with_name("cube-single-play-v0-val.npz"), tmp_path)
    with pytest.raises(NonFiniteBatchError, match="observations"):
        train(tiny_config(tmp_path / "cube-single-play-v0.npz", tmp_path / "run", eval_episodes=0), progress=False)


def test_bad_override_key_is_named():
    from trainer.config import build_config
    with pytest.raises(ValueError, match="unknown config key 'agent.deltaa'"):
        build_config(overrides={"agent.deltaa": "0.1"})


def test_shipped_policies_load_by_name_and_unknown_names_list_them(tmp_path):
    from trainer.checkpoint import SHIPPED_POLICIES, CheckpointError, load_checkpoint

    r = _cli("eval", "--list-policies")
    assert r.returncode == 0 and r.stdout.split() == list(SHIPPED_POLICIES)
    assert load_checkpoint("cube-single-task1")[1]["env"] == "cube-single-play-singletask-task1-v0"
    r = _cli("eval", "--checkpoint", "cube-single-task9", "--episodes", "1")
    assert r.returncode == 2 and "shipped policies: cube-single-task1" in r.stderr
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        load_checkpoint(tmp_path)  # a path is still a path
