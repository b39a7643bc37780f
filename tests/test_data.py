"""Dataset generation, loading through ogbench itself, and QAM's chunk semantics."""
import os

import numpy as np
import ogbench
import pytest
import torch

from trainer.data.dataset import ChunkSampler, load_task_datasets
from trainer.data.generate import generate_play_dataset


def test_generated_file_is_ogbench_format_and_loads_with_ogbench(tiny_dataset):
    with np.load(tiny_dataset) as f:
        assert set(f.files) == {"observations", "actions", "terminals", "qpos", "qvel"}
        assert f["observations"].shape == (900, 28) and f["actions"].shape == (900, 5)
        assert f["terminals"].dtype == bool and f["terminals"].sum() == 3   # one time-out per episode
        assert np.abs(f["actions"]).max() <= 1.0
    _, train, val = ogbench.make_env_and_datasets("cube-single-play-singletask-task1-v0",
                                                  dataset_path=str(tiny_dataset))
    assert train["observations"].shape[0] == 897  # the last row of each episode is dropped
    assert set(np.unique(train["rewards"])) <= {-1.0, 0.0}
    assert np.array_equal(train["masks"], (train["rewards"] != 0).astype(train["masks"].dtype))


def test_generation_is_seeded(tmp_path):
    a, _ = generate_play_dataset("cube-single", 1, tmp_path / "a", seed=3, episode_steps=50, progress=False)
    b, _ = generate_play_dataset("cube-single", 1, tmp_path / "b", seed=3, episode_steps=50, progress=False)
    c, _ = generate_play_dataset("cube-single", 1, tmp_path / "c", seed=4, episode_steps=50, progress=False)
    with np.load(a) as fa, np.load(b) as fb, np.load(c) as fc:
        assert all(np.array_equal(fa[k], fb[k]) for k in fa.files)
        assert not np.array_equal(fa["actions"], fc["actions"])
    from trainer.data.generate import content_digest
    assert content_digest(a) == content_digest(b) != content_digest(c)


def test_generation_gives_the_same_arrays_whatever_simd_the_cpu_has(tmp_path):
    # A Zen 3 runs numpy's AVX2 kernels, a Zen 4 or 5 its AVX-512 ones, which round differently (cube-double's
    # episodes parted at step 70): the caller here runs the CPU's own kernels, the subprocess's only AVX2's.
    import subprocess
    import sys

    from trainer.data.generate import content_digest
    here, _ = generate_play_dataset("cube-double", 1, tmp_path / "here", seed=0, episode_steps=150, progress=False)
    code = ("import sys; from trainer.data.generate import generate_play_dataset as g; "
            "g('cube-double', 1, sys.argv[1], seed=0, episode_steps=150, progress=False)")
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR AVX512F AVX512_SKX"}
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "avx2")], env=env, check=True, timeout=120)
    assert content_digest(here) == content_digest(tmp_path / "avx2" / "cube-double-play-v0.npz")


def test_the_generation_worker_disables_only_numpys_targets_above_avx2(monkeypatch):
    from trainer.data import generate
    monkeypatch.setattr(generate, "_numpy_dispatch", lambda: (
        ["X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR"], {"X86_V3": True, "X86_V4": True, "AVX512_ICL": True}))
    monkeypatch.setenv("NPY_DISABLE_CPU_FEATURES", "AVX512_ICL")
    assert generate.portable_numpy_env() == {"NPY_DISABLE_CPU_FEATURES": "AVX512_ICL X86_V4 AVX512_SPR"}
    assert generate.generation_simd()["simd"] == ["X86_V3"]
    monkeypatch.delenv("NPY_DISABLE_CPU_FEATURES")
    monkeypatch.setattr(generate, "_numpy_dispatch", lambda: (["ASIMDHP", "ASIMDDP"], {"ASIMDHP": True}))
    assert generate.portable_numpy_env() == {}  # aarch64: nothing above the portable level to disable


@pytest.mark.parametrize("domain,obs_dim", [("cube-double", 37), ("scene", 40), ("puzzle-3x3", 55)])
def test_other_domains_generate_and_load(tmp_path, domain, obs_dim):
    train, val = generate_play_dataset(domain, 1, tmp_path, seed=0, episode_steps=60, progress=False)
    assert val.exists()
    env_name = f"{domain}-play-singletask-task1-v0"
    tr, _ = load_task_datasets(env_name, dataset_path=str(train))
    assert tr["observations"].shape[1] == obs_dim
    if domain in ("scene", "puzzle-3x3"):  # QAM's sparse relabelling
        assert set(np.unique(tr["rewards"])) <= {-1.0, 0.0}


def _toy_sampler(terminals, rewards, masks, h=3, gamma=0.5):
    n = len(terminals)
    arrays = {"observations": np.arange(n, dtype=np.float32)[:, None],
              "next_observations": np.arange(1, n + 1, dtype=np.float32)[:, None],
              "actions": np.arange(n, dtype=np.float32)[:, None],
              "rewards": np.asarray(rewards, np.float32), "masks": np.asarray(masks, np.float32),
              "terminals": np.asarray(terminals, np.float32)}
    return ChunkSampler.from_arrays(arrays, h, gamma)


def test_chunk_semantics_match_qam_sample_sequence():
    # episode boundary after index 1 (terminal at 1); a success state (mask 0) at index 4
    s = _toy_sampler(terminals=[0, 1, 0, 0, 0, 0], rewards=[-1, -1, -1, -1, 0, -1], masks=[1, 1, 1, 1, 0, 1])
    b = s.chunks_at(torch.tensor([0, 2, 3]))
    # start 0: steps 0,1 valid, step 2 crosses the boundary -> valid[-1] = 0, reward -1 - 0.5
    assert b["valid"].tolist() == [0.0, 1.0, 1.0]
    assert b["rewards"].tolist() == pytest.approx([-1.5, -1 - 0.5 + 0.0, -1 + 0.0 - 0.25])
    assert b["masks"].tolist() == [1.0, 0.0, 0.0]
    assert b["next_observations"][:, 0].tolist() == [2.0, 5.0, 6.0]  # last valid next obs
    assert b["actions"].tolist() == [[0, 1, 2], [2, 3, 4], [3, 4, 5]]
    assert b["observations"][:, 0].tolist() == [0.0, 2.0, 3.0]


def test_sampler_batches_have_expected_shapes(tiny_dataset):
    train, _ = load_task_datasets("cube-single-play-singletask-task1-v0", dataset_path=str(tiny_dataset))
    batch = ChunkSampler.from_arrays(train, 5, 0.99).sample(64, torch.Generator().manual_seed(0))
    assert batch["actions"].shape == (64, 25) and batch["observations"].shape == (64, 28)
    assert np.abs(batch["actions"].numpy()).max() < 1.0  # clipped to 1 - 1e-5 like QAM
