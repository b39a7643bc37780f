"""Datasets: load OGBench .npz files (generated here or released), relabel for one task, sample chunks.

Chunk sampling follows QAM's `Dataset.sample_sequence` exactly (docs/qam-reference.md §3): start indices uniform over
[0, size - h], `valid[i] = 1 - cummax(terminals)[i-1]`, the discounted h-step reward, the min mask
over valid steps, and the last valid next observation. All vectorised: no loop over samples.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from trainer.envs import EnvSpec, parse_env_name
from trainer.errors import ConfigError, UserError

ACTION_CLIP = 1 - 1e-5  # QAM clips dataset actions to [-1 + 1e-5, 1 - 1e-5]
REQUIRED_KEYS = ("observations", "actions", "terminals", "qpos", "qvel")


class DatasetError(UserError, FileNotFoundError):
    """A dataset file is missing, truncated or malformed."""


def dataset_paths(spec: EnvSpec, dataset_path: str | None, dataset_dir: str | None) -> tuple[Path, Path]:
    if dataset_path:
        train = Path(dataset_path).expanduser()
    else:
        train = Path(dataset_dir or "~/.ogbench/data").expanduser() / f"{spec.dataset_name}.npz"
    val = train.with_name(train.name.replace(".npz", "-val.npz"))
    for path in (train, val):
        if not path.exists():
            raise DatasetError(
                f"dataset file not found: {path}\n  generate one with: preflow data generate "
                f"--domain {spec.domain} --out {train.parent}\n  or pass --dataset-path to a released OGBench file")
    return train, val


def _check_npz(path: Path) -> None:
    """Open every array once so a truncated or corrupt file fails here, with its name, not in ogbench."""
    try:
        with np.load(path) as f:
            missing = [k for k in REQUIRED_KEYS if k not in f.files]
            if missing:
                raise DatasetError(f"{path} is not an OGBench dataset: missing arrays {missing} (has {f.files})")
            lengths = {k: len(f[k]) for k in f.files}
    except DatasetError:
        raise
    except (zipfile.BadZipFile, EOFError, ValueError, OSError) as e:
        raise DatasetError(f"{path} is truncated or corrupt ({type(e).__name__}: {e}); regenerate it") from e
    if len(set(lengths.values())) != 1:
        raise DatasetError(f"{path} has arrays of different lengths: {lengths}")
    if min(lengths.values()) < 2:
        raise DatasetError(f"{path} holds fewer than 2 rows")


def load_task_datasets(env_name: str, dataset_path: str | None = None, dataset_dir: str | None = None):
    """Load train and val transitions relabelled for the single task in `env_name`.

    Returns (train, val) dicts of float32 arrays: observations, actions, rewards, masks, terminals,
    next_observations. Sparse domains get QAM's `rewards = -(rewards != 0)`.
    """
    import ogbench

    spec = parse_env_name(env_name)
    train_path, val_path = dataset_paths(spec, dataset_path, dataset_dir)
    for path in (train_path, val_path):
        _check_npz(path)
    _, train, val = ogbench.make_env_and_datasets(spec.name, dataset_path=str(train_path))
    return _prepare(train, spec), _prepare(val, spec)


def _prepare(d: dict, spec: EnvSpec) -> dict[str, np.ndarray]:
    out = {k: np.asarray(d[k], dtype=np.float32) for k in
           ("observations", "actions", "rewards", "masks", "terminals", "next_observations")}
    out["actions"] = np.clip(out["actions"], -ACTION_CLIP, ACTION_CLIP)
    if spec.sparse:
        out["rewards"] = -(out["rewards"] != 0).astype(np.float32)
    return out


TRANSITION_KEYS = ("observations", "actions", "rewards", "masks", "terminals", "next_observations")


@dataclass
class ChunkSampler:
    """Samples (B, h)-step chunks from flat transition arrays held as torch tensors.

    `capacity` rows are allocated and the first `size` are filled, so the online replay buffer
    (offline data + appended transitions, docs/qam-reference.md §6) is the same object as the offline dataset.
    """

    data: dict[str, torch.Tensor]
    horizon: int
    discount: float
    size: int = -1

    def __post_init__(self):
        if self.size < 0:
            self.size = self.data["observations"].shape[0]

    @property
    def device(self) -> torch.device:
        return self.data["observations"].device

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], horizon: int, discount: float,
                    extra_capacity: int = 0, device: str | torch.device = "cpu") -> "ChunkSampler":
        """The rows resident on `device` (a GPU run samples there with no host copy per update)."""
        size = len(arrays["observations"])
        data = {}
        for k in TRANSITION_KEYS:
            v = torch.as_tensor(arrays[k]).to(device)
            data[k] = torch.cat([v, v.new_zeros((extra_capacity, *v.shape[1:]))]) if extra_capacity else v
        return cls(data, horizon, discount, size)

    @property
    def capacity(self) -> int:
        return self.data["observations"].shape[0]

    def add(self, transition: dict[str, np.ndarray | float]) -> None:
        """Append one transition (QAM: terminals = terminated or truncated, masks = 1 - terminated)."""
        if self.size >= self.capacity:
            raise RuntimeError(f"replay buffer full ({self.capacity} transitions)")
        for k in TRANSITION_KEYS:
            self.data[k][self.size] = torch.as_tensor(transition[k], dtype=self.data[k].dtype)
        self.size += 1

    def rows(self, start: int, stop: int | None = None) -> dict[str, torch.Tensor]:
        return {k: v[start:self.size if stop is None else stop].clone() for k, v in self.data.items()}

    def extend(self, rows: dict[str, torch.Tensor]) -> None:
        n = len(rows["observations"])
        if self.size + n > self.capacity:
            raise RuntimeError(f"cannot restore {n} rows into a buffer with {self.capacity - self.size} free")
        for k in TRANSITION_KEYS:
            self.data[k][self.size:self.size + n] = rows[k]
        self.size += n

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        h = self.horizon
        if self.size < h:
            raise ConfigError(f"dataset has {self.size} transitions, fewer than the chunk length {h}")
        start = torch.randint(0, self.size - h + 1, (batch_size,), generator=generator, device=self.device)
        return self.chunks_at(start)

    def sample_split(self, batch_size: int, split: int, share: float,
                     generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """A fixed `share` of the batch from the rows after `split` (the online transitions), the rest from
        the rows before it: RLPD's symmetric sampling (Ball et al., 2023). No chunk crosses `split`."""
        h = self.horizon
        if split < h or self.size - split < h:
            raise ConfigError(f"both sides of row {split} need at least {h} transitions (have {split}, "
                             f"{self.size - split})")
        n_new = round(batch_size * share)
        start = torch.cat([torch.randint(0, split - h + 1, (batch_size - n_new,), generator=generator,
                                         device=self.device),
                           torch.randint(split, self.size - h + 1, (n_new,), generator=generator, device=self.device)])
        return self.chunks_at(start)

    def chunks_at(self, start: torch.Tensor) -> dict[str, torch.Tensor]:
        d, h = self.data, self.horizon
        idx = start[:, None] + torch.arange(h, device=start.device)               # (B, h)
        terminals = d["terminals"][idx]
        done_before = torch.cummax(terminals, dim=1).values
        valid = torch.cat([torch.ones_like(terminals[:, :1]), 1.0 - done_before[:, :-1]], dim=1)
        discounts = self.discount ** torch.arange(h, dtype=torch.float32, device=start.device)
        rewards = (d["rewards"][idx] * discounts * valid).sum(1)                 # discounted h-step reward
        masks = torch.where(valid > 0, d["masks"][idx], torch.ones_like(valid)).min(1).values
        last_valid = valid.sum(1).long() - 1
        next_obs = d["next_observations"][start + last_valid]
        return {
            "observations": d["observations"][start],
            "actions": d["actions"][idx].reshape(len(start), -1),               # flattened chunk (B, h*A)
            "rewards": rewards,
            "masks": masks,
            "valid": valid[:, -1],
            "next_observations": next_obs,
        }
