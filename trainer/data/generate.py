"""Regenerate OGBench manipulation "play" datasets with the ogbench package's scripted oracles.

    preflow data generate --domain cube-single --episodes 200 --out data/

Follows the semantics of OGBench's official `generate_manipspace.py` (see docs/ogbench-data.md):
PlanOracles with noise 0.1 and smoothing 0.5, no random actions, subtask chaining via
`set_new_target(p_stack)`, the scene health check, 1001-step episodes, and a `-val` file with
episodes//10 more episodes. Unlike the official script, runs are seeded and reproducible: the same seed gives the
same arrays on any x86-64 CPU with AVX2 (see `portable_numpy_env`). Files are written in OGBench's npz format,
atomically (temp file, fsync, rename).
"""
from __future__ import annotations

import multiprocessing
import os
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from tqdm import tqdm

from trainer.atomic import atomic_file
from trainer.envs import GENERATABLE, UnknownEnvError
from trainer.errors import ConfigError

EPISODE_STEPS = 1001

# numpy picks its SIMD kernels (sin, arctan2, ... in the oracles and the env's observations) for the CPU it runs on,
# and its AVX-512 kernels round differently from its AVX2 ones: the same seed gave other cube-double episodes on a
# Zen 4 or Zen 5 EPYC than on a Zen 3 from step 70 on, so a run could not resume on another machine's data
# (docs/ogbench-data.md). The episodes are therefore collected in a fresh interpreter whose numpy stops at x86-64-v3
# (AVX2 + FMA), which every x86-64 server of the last decade runs.
_ABOVE_PORTABLE_SIMD = ("AVX512", "X86_V4")


def _numpy_dispatch() -> tuple[list[str], dict[str, bool]]:
    """numpy's dispatched SIMD targets and which of them this process runs."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # numpy 1.x
        from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    return list(__cpu_dispatch__), dict(__cpu_features__)


def portable_numpy_env() -> dict[str, str]:
    """The environment for a generation worker: numpy's targets above AVX2 disabled (none where numpy has none)."""
    dispatch, _ = _numpy_dispatch()
    disabled = os.environ.get("NPY_DISABLE_CPU_FEATURES", "").split()
    disabled += [t for t in dispatch if t.startswith(_ABOVE_PORTABLE_SIMD) and t not in disabled]
    return {"NPY_DISABLE_CPU_FEATURES": " ".join(disabled)} if disabled else {}


def generation_simd() -> dict:
    """What a generation worker's numpy computes with: its version and the dispatched targets it may use."""
    dispatch, features = _numpy_dispatch()
    disabled = portable_numpy_env().get("NPY_DISABLE_CPU_FEATURES", "").split()
    return {"numpy": np.__version__, "simd": [t for t in dispatch if features.get(t) and t not in disabled]}


def _p_stack(domain: str, rng: np.random.RandomState) -> float:
    if domain == "cube-single":
        return 0.0
    if domain == "cube-double":
        return rng.uniform(0.0, 0.25)
    if domain == "cube-triple":
        return rng.uniform(0.05, 0.35)
    if domain == "cube-quadruple":
        return rng.uniform(0.1, 0.5)
    return 0.5


def _make_oracles(domain: str, env, noise: float, smoothing: float) -> dict:
    from ogbench.manipspace.oracles.plan.button_plan import ButtonPlanOracle
    from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle
    from ogbench.manipspace.oracles.plan.drawer_plan import DrawerPlanOracle
    from ogbench.manipspace.oracles.plan.window_plan import WindowPlanOracle

    kw = dict(env=env, noise=noise, noise_smoothing=smoothing)
    if domain.startswith("cube"):
        return {"cube": CubePlanOracle(**kw)}
    if domain == "scene":
        return {"cube": CubePlanOracle(**kw), "button": ButtonPlanOracle(**kw),
                "drawer": DrawerPlanOracle(**kw), "window": WindowPlanOracle(**kw)}
    return {"button": ButtonPlanOracle(gripper_always_closed=True, **kw)}  # puzzle


def _scene_is_healthy(qpos: np.ndarray) -> bool:
    """The official health check: the block must stay visible unless it is in the drawer."""
    block = qpos[:, 14:17]
    too_right = (block[:, 1] >= 0.29).any()
    too_left = ((block[:, 1] <= -0.3) & ((block[:, 2] < 0.06) | (block[:, 2] > 0.08))).any()
    return not (too_right or too_left)


def _collect_episode(env, oracles, domain, rng, episode_steps) -> dict[str, list]:
    ob, info = env.reset()
    p_stack = _p_stack(domain, rng)
    agent = oracles[info["privileged/target_task"]]
    agent.reset(ob, info)
    has_buttons = hasattr(env.unwrapped, "_cur_button_states")
    ep = defaultdict(list)
    for _ in range(episode_steps):
        action = np.clip(np.asarray(agent.select_action(ob, info)), -1, 1)
        next_ob, _, terminated, truncated, info = env.step(action)
        if agent.done:  # chain the next subtask within the same episode
            agent_ob, agent_info = env.unwrapped.set_new_target(p_stack=p_stack)
            agent = oracles[agent_info["privileged/target_task"]]
            agent.reset(agent_ob, agent_info)
        ep["observations"].append(ob)
        ep["actions"].append(action)
        ep["terminals"].append(terminated or truncated)
        ep["qpos"].append(info["prev_qpos"])
        ep["qvel"].append(info["prev_qvel"])
        if has_buttons:
            ep["button_states"].append(info["prev_button_states"])
        ob = next_ob
        if terminated or truncated:
            break
    return ep


def _to_arrays(rows: dict[str, list]) -> dict[str, np.ndarray]:
    dtypes = {"terminals": bool, "button_states": np.int64}
    return {k: np.asarray(v, dtype=dtypes.get(k, np.float32)) for k, v in rows.items()}


def content_digest(path: str | Path) -> str:
    """sha256 over a dataset's arrays (name, dtype, shape and bytes, in name order), whatever the npz container's
    metadata: two generations hold the same data exactly when their digests agree."""
    import hashlib

    digest = hashlib.sha256()
    with np.load(path) as data:
        for name in sorted(data.files):
            array = np.ascontiguousarray(data[name])
            digest.update(f"{name}:{array.dtype.str}:{array.shape}".encode())
            digest.update(array.tobytes())
    return digest.hexdigest()


def save_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_file(path) as f:
        np.savez_compressed(f, **arrays)


def generate_play_dataset(domain: str, num_episodes: int, out_dir: str | Path, seed: int = 0,
                          noise: float = 0.1, noise_smoothing: float = 0.5,
                          episode_steps: int = EPISODE_STEPS, progress: bool = True) -> tuple[Path, Path]:
    """Generate ``<out_dir>/<domain>-play-v0.npz`` (num_episodes) and its ``-val.npz`` (num_episodes//10).

    Returns the two paths. The output loads with ``ogbench.make_env_and_datasets(..., dataset_path=)``. The episodes
    are collected in a spawned worker under `portable_numpy_env`; its errors are raised here.
    """
    if domain not in GENERATABLE:
        raise UnknownEnvError(f"cannot generate data for {domain!r}; generatable domains: {list(GENERATABLE)}")
    if num_episodes < 1:
        raise ConfigError(f"num_episodes must be >= 1, got {num_episodes}")
    args = (domain, num_episodes, out_dir, seed, noise, noise_smoothing, episode_steps, progress)
    with _environment(portable_numpy_env()):  # a spawned worker takes os.environ as it is at its start
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as worker:
            return worker.submit(_generate_here, *args).result()


@contextmanager
def _environment(values: dict[str, str]):
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _generate_here(domain: str, num_episodes: int, out_dir: str | Path, seed: int, noise: float,
                   noise_smoothing: float, episode_steps: int, progress: bool) -> tuple[Path, Path]:
    import gymnasium
    import ogbench.manipspace  # noqa: F401  (registers the envs)

    # The oracles draw from numpy's global RNG; the env from its own seeded generator.
    np.random.seed(seed)
    rng = np.random.RandomState(seed + 1)
    env = gymnasium.make(f"{domain}-v0", terminate_at_goal=False, mode="data_collection",
                         max_episode_steps=episode_steps)
    env.reset(seed=seed)
    oracles = _make_oracles(domain, env, noise, noise_smoothing)
    num_val = max(1, num_episodes // 10)
    splits: list[dict[str, list]] = [defaultdict(list), defaultdict(list)]
    for ep_idx in tqdm(range(num_episodes + num_val), desc=f"generate {domain}", disable=not progress):
        while True:
            ep = _collect_episode(env, oracles, domain, rng, episode_steps)
            if domain != "scene" or _scene_is_healthy(np.asarray(ep["qpos"])):
                break
        split = splits[0] if ep_idx < num_episodes else splits[1]
        for k, v in ep.items():
            split[k].extend(v)
    env.close()
    train_path = Path(out_dir) / f"{domain}-play-v0.npz"
    val_path = Path(out_dir) / f"{domain}-play-v0-val.npz"
    save_npz_atomic(val_path, _to_arrays(splits[1]))
    save_npz_atomic(train_path, _to_arrays(splits[0]))
    return train_path, val_path
