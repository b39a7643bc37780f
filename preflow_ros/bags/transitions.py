"""Episode bags -> the trainer's chunk transitions (`trainer.data.episodes`), checked before use.

    arrays, report = load_bag_transitions("bags/run1", expect, horizon=5, discount=0.99)

Every bag is read with `bags.reader.read_episode`. One that is truncated beyond recovery, from another
task, with another observation or action size, from another checkpoint family (method, sizes,
horizon), or holding NaN/inf is an error naming the file and the reason; with `skip_bad` it is skipped
and counted instead. Crashed episodes (`.incomplete.mcap`, `.mcap.partial`) are used only with
`include_incomplete`. Nothing is modified or deleted. The report lists every file used with its
sha256, which the fine-tuned checkpoint records.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from preflow_ros.bags.layout import INCOMPLETE_SUFFIX, PARTIAL_SUFFIX, BagError
from preflow_ros.bags.reader import episode_files, read_episode
from preflow_ros.bags.writer import sha256_file
from preflow_ros.interface import topics
from preflow_ros.interface.conversions import DEFAULT_DT_NS
from trainer.data.episodes import CHUNK_KEYS, RecordedEpisode, decision_transitions

FAMILY_KEYS = ("method", "obs_dim", "action_dim", "horizon")  # what makes two checkpoints' data comparable


@dataclass
class Expectation:
    env: str
    obs_dim: int
    action_dim: int
    family: dict                       # FAMILY_KEYS of the checkpoint being fine-tuned
    accept_other_checkpoints: bool = False


@dataclass
class BagReport:
    used: list[dict] = field(default_factory=list)       # {"file", "sha256", "transitions", ...}
    skipped: list[dict] = field(default_factory=list)    # {"file", "reason"}
    transitions: int = 0

    @property
    def content_hash(self) -> str:
        import hashlib

        return hashlib.sha256("".join(sorted(u["sha256"] for u in self.used)).encode()).hexdigest()


def _is_incomplete(path: Path) -> bool:
    return path.name.endswith((INCOMPLETE_SUFFIX, PARTIAL_SUFFIX))


def check_episode(ep, expect: Expectation) -> None:
    """Raise BagError naming what makes this episode unfit for the checkpoint being fine-tuned."""
    if ep.env and ep.env != expect.env:
        raise BagError(f"{ep.path.name}: recorded on task {ep.env}, the checkpoint is for {expect.env}")
    if ep.obs.ndim != 2 or ep.obs.shape[1] != expect.obs_dim:
        raise BagError(f"{ep.path.name}: observations of size {ep.obs.shape[1:]} (expected {expect.obs_dim})")
    for name, arr in ((topics.ACTION_CHUNK, ep.chunks), (topics.EXECUTED_ACTION, ep.executed)):
        if arr.size and arr.shape[-1] != expect.action_dim:
            raise BagError(f"{ep.path.name}: {name} of size {arr.shape[-1]} (expected {expect.action_dim})")
    for name, arr in ((topics.OBSERVATION, ep.obs), (topics.ACTION_CHUNK, ep.chunks),
                      (topics.EXECUTED_ACTION, ep.executed), (topics.REWARD, ep.rewards)):
        if arr.size and not np.isfinite(arr).all():
            raise BagError(f"{ep.path.name}: {name} holds NaN/inf")
    config = ep.run.get("checkpoint", {}).get("config", {})
    family = {k: config.get(k) for k in FAMILY_KEYS}
    if config and family != expect.family and not expect.accept_other_checkpoints:
        raise BagError(f"{ep.path.name}: recorded with a checkpoint of another family {family} (fine-tuning "
                       f"{expect.family}); pass --bags-any-checkpoint to use it anyway")
    if len(ep.chunks) and len(ep.decision_obs()) != len(ep.chunks):
        raise BagError(f"{ep.path.name}: chunks and observations do not pair up")


def recorded_episode(ep) -> RecordedEpisode:
    dt_ns = int(round(ep.chunk_dt * 1e9)) or int(ep.episode.get("dt_ns") or DEFAULT_DT_NS)
    outcome = ep.outcome or {}
    ended = bool(outcome.get("complete")) and outcome.get("length") is not None
    length = int(outcome["length"]) if ended else None
    rewards = ep.rewards[:length] if ended else ep.rewards
    order = np.argsort(ep.executed_stamp_ns, kind="stable")
    return RecordedEpisode(decision_obs=ep.decision_obs(), decision_stamp_ns=ep.chunk_stamp_ns, chunks=ep.chunks,
                           rewards=rewards, dt_ns=dt_ns, executed=ep.executed[order] if len(ep.executed) else None,
                           ended=ended and len(rewards) == length,
                           terminated=ended and outcome.get("reason") == "terminated")


def bag_files(paths: str | Path | list) -> list[Path]:
    """Episode bags from a file, a directory, or several of either (a list, or comma-separated)."""
    if isinstance(paths, (str, Path)):
        paths = [p for p in str(paths).split(",") if p]
    return [f for p in paths for f in episode_files(p)]


def load_bag_transitions(path: str | Path | list, expect: Expectation, horizon: int, discount: float,
                         include_incomplete: bool = False, skip_bad: bool = False):
    """(arrays of `CHUNK_KEYS`, BagReport) from bag files or directories (see `bag_files`)."""
    parts, report = [], BagReport()
    for file in bag_files(path):
        if _is_incomplete(file) and not include_incomplete:
            report.skipped.append({"file": file.name, "reason": "incomplete (use --bags-incomplete to include)"})
            continue
        try:
            ep = read_episode(file)
            check_episode(ep, expect)
            arrays, stats = decision_transitions(recorded_episode(ep), horizon, discount)
        except BagError as e:
            if not skip_bad:
                raise BagError(f"{file}: {e}".replace(f"{file}: {file.name}: ", f"{file}: ")) from None
            report.skipped.append({"file": file.name, "reason": str(e)})
            continue
        parts.append(arrays)
        report.used.append({"file": str(file), "sha256": sha256_file(file), "transitions": stats.transitions,
                            "dropped_no_next_observation": stats.no_next_observation,
                            "actions_from": stats.executed_from, "complete": ep.complete})
    if not parts:
        raise BagError(f"no usable episode bags in {path} ({len(report.skipped)} skipped: "
                       f"{report.skipped[0]['reason'] if report.skipped else 'none found'})")
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in CHUNK_KEYS}
    report.transitions = len(arrays["observations"])
    return arrays, report
