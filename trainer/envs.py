"""OGBench single-task environment names: parsing, validation and construction; the MuJoCo
model and data inside a made env.

A full name is ``<domain>-<dataset type>-singletask-task<N>-v0`` as in QAM/OGBench, e.g.
``cube-single-play-singletask-task1-v0``. Bad names fail here with the list of valid ones,
never later inside gymnasium.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from trainer.errors import UserError

# domain -> (default dataset type, singletask episode length)
DOMAINS: dict[str, tuple[str, int]] = {
    "cube-single": ("play", 200),
    "cube-double": ("play", 500),
    "cube-triple": ("play", 1000),
    "cube-quadruple": ("play", 1000),
    "scene": ("play", 750),
    "puzzle-3x3": ("play", 500),
    "puzzle-4x4": ("play", 500),
    "antmaze-large": ("navigate", 1000),
    "antmaze-giant": ("navigate", 1000),
    "humanoidmaze-medium": ("navigate", 2000),
    "humanoidmaze-large": ("navigate", 2000),
}
DATASET_TYPES = ("play", "noisy", "navigate", "stitch")
# Domains whose play data our generator can make with OGBench's scripted oracles.
GENERATABLE = ("cube-single", "cube-double", "cube-triple", "cube-quadruple", "scene", "puzzle-3x3", "puzzle-4x4")
# QAM's `--sparse` domains (docs/qam-reference.md §4): reward becomes -1 unless fully solved.
SPARSE_DOMAINS = ("scene", "puzzle-3x3", "puzzle-4x4")

_NAME = re.compile(r"^(?P<domain>.+?)-(?P<dtype>[a-z]+)-singletask-task(?P<task>[1-5])-v0$")


class UnknownEnvError(UserError, ValueError):
    """Raised for an env name that is not an OGBench single-task manipulation/navigation task."""


@dataclass(frozen=True)
class EnvSpec:
    domain: str
    dataset_type: str
    task: int

    @property
    def name(self) -> str:
        return f"{self.domain}-{self.dataset_type}-singletask-task{self.task}-v0"

    @property
    def dataset_name(self) -> str:
        """The OGBench dataset file stem, e.g. ``cube-single-play-v0``."""
        return f"{self.domain}-{self.dataset_type}-v0"

    @property
    def max_episode_steps(self) -> int:
        return DOMAINS[self.domain][1]

    @property
    def sparse(self) -> bool:
        return self.domain in SPARSE_DOMAINS


def valid_names() -> list[str]:
    return [f"{d}-{t}-singletask-task{n}-v0" for d, (t, _) in DOMAINS.items() for n in range(1, 6)]


def parse_env_name(name: str) -> EnvSpec:
    """Parse a full env name; also accepts the short form ``cube-single`` / ``cube-single-task3``."""
    short = re.match(r"^(?P<domain>[a-z0-9x-]+?)(?:-task(?P<task>[1-5]))?$", name)
    if short and short["domain"] in DOMAINS:
        return EnvSpec(short["domain"], DOMAINS[short["domain"]][0], int(short["task"] or 1))
    m = _NAME.match(name)
    if not m or m["domain"] not in DOMAINS or m["dtype"] not in DATASET_TYPES:
        raise UnknownEnvError(
            f"unknown env {name!r}. Valid names are <domain>-<type>-singletask-task<1..5>-v0 with domain in "
            f"{sorted(DOMAINS)} and type in {list(DATASET_TYPES)}, e.g.:\n  " + "\n  ".join(valid_names()[::5])
        )
    return EnvSpec(m["domain"], m["dtype"], int(m["task"]))


def make_env(name: str, **kwargs):
    """Make the OGBench single-task evaluation env (terminates at success, 'pre' success timing)."""
    import ogbench  # heavy import; keep module import cheap

    spec = parse_env_name(name)
    return ogbench.make_env_and_datasets(spec.name, env_only=True, **kwargs)


def mujoco_model_data(env):
    """(MjModel, MjData) of an OGBench env, (None, None) without MuJoCo. Manipspace envs keep them as
    _model/_data, locomotion (gymnasium's MujocoEnv) as model/data. The data is the simulation's own:
    read it, never write it (preflow_ros/viz/mujoco_scene.py says why)."""
    u = env.unwrapped
    model = getattr(u, "_model", None) or getattr(u, "model", None)
    data = getattr(u, "_data", None) or getattr(u, "data", None)
    return model, data
