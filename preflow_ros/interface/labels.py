"""Feature labels of OGBench observation and action vectors (the `name` fields on the wire).

The vector is always read by position; labels let a human (or a real robot's driver) check the
meaning of each entry. Cube domains get names from OGBench's `CubeEnv.compute_observation`
layout; other domains get positional names `obs/NN`, which are just as consistent between the
bridge and the policy node because both derive them from the env name and dimension.
"""
from __future__ import annotations

from trainer.envs import parse_env_name

UR5E_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
CUBE_COUNTS = {"cube-single": 1, "cube-double": 2, "cube-triple": 3, "cube-quadruple": 4}
# OGBench manipulation's relative end-effector action (ManipSpaceEnv docstring).
MANIP_ACTIONS = ("effector_dx", "effector_dy", "effector_dz", "effector_dyaw", "gripper_dopening")


def _cube_labels(num_cubes: int) -> list[str]:
    labels = [f"joint_pos/{j}" for j in UR5E_JOINTS] + [f"joint_vel/{j}" for j in UR5E_JOINTS]
    labels += ["effector_pos/x", "effector_pos/y", "effector_pos/z", "effector_yaw/cos", "effector_yaw/sin",
               "gripper_opening", "gripper_contact"]
    for i in range(num_cubes):
        labels += [f"block_{i}_pos/{c}" for c in "xyz"] + [f"block_{i}_quat/{c}" for c in "wxyz"]
        labels += [f"block_{i}_yaw/cos", f"block_{i}_yaw/sin"]
    return labels


def num_cubes(env_name: str) -> int:
    """Cubes in the env's scene (0 outside the cube domains)."""
    return CUBE_COUNTS.get(parse_env_name(env_name).domain, 0)


def observation_labels(env_name: str, obs_dim: int) -> list[str]:
    domain = parse_env_name(env_name).domain
    if domain in CUBE_COUNTS:
        labels = _cube_labels(CUBE_COUNTS[domain])
        if len(labels) == obs_dim:
            return labels
    return [f"obs/{i:02d}" for i in range(obs_dim)]


def action_labels(env_name: str, action_dim: int) -> list[str]:
    spec = parse_env_name(env_name)
    if spec.dataset_type != "navigate" and action_dim == len(MANIP_ACTIONS):
        return list(MANIP_ACTIONS)
    return [f"action/{i:02d}" for i in range(action_dim)]
