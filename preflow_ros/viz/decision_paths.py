"""A decision drawn as gripper paths: the one geometry the Rerun view and the RViz/Foxglove markers share.

OGBench manipulation actions are relative end-effector moves (ManipSpaceEnv: xyz deltas of up to 0.05 m
per step at |a| = 1), so an action chunk is a path of h + 1 waypoints from where the gripper is. The K
proposals are coloured by Q on the light-to-deep blue ramp of `rerun_view.q_colors`, the pick and the
chunk sent in their own colours. `preflow_ros/viz/rerun_viz.py` logs these paths, `preflow_ros/viz/markers.py`
turns the same ones into a MarkerArray.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from preflow_ros.viz import rerun_view as rv

ACTION_POSITION_SCALE_M = 0.05  # ManipSpaceEnv's action_range for x, y, z (metres per unit action)
# OGBench's cube observations carry the effector position as (p - centre) * 10 (CubeEnv.compute_observation).
OBS_XYZ_CENTER, OBS_XYZ_SCALE = np.array([0.425, 0.0, 0.0]), 10.0
EFFECTOR_LABELS = ["effector_pos/x", "effector_pos/y", "effector_pos/z"]


def planned_path(start: np.ndarray, chunk: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(h+1, 3) effector waypoints: each action moves the target by its xyz delta (unnormalised)."""
    deltas = np.clip(np.asarray(chunk)[:, :3], -1.0, 1.0) * scale
    return np.vstack([start, start + np.cumsum(deltas, axis=0)])


def effector_from_observation(labels: list[str], obs: np.ndarray) -> np.ndarray | None:
    """The gripper position in the world frame when the observation layout (`labels.observation_labels`)
    carries it, else None."""
    if labels[12:15] != EFFECTOR_LABELS:
        return None
    return np.asarray(obs[12:15], dtype=np.float64) / OBS_XYZ_SCALE + OBS_XYZ_CENTER


@dataclass
class DecisionPaths:
    proposals: list[np.ndarray]  # K paths of (h+1, 3)
    colors: np.ndarray           # (K, 4) uint8, by Q
    draw_order: np.ndarray       # low Q first, so the better proposals are drawn on top
    selected: np.ndarray         # the critic's pick
    sent: np.ndarray             # the chunk that went out (refined, then limited by the node)


def decision_paths(start: np.ndarray, proposals, q_values, selected: int, chunk, scale) -> DecisionPaths:
    q, scale = np.asarray(q_values, dtype=np.float64), np.asarray(scale, dtype=np.float64)
    paths = [planned_path(start, p, scale) for p in np.asarray(proposals)]
    return DecisionPaths(paths, rv.q_colors(q), np.argsort(q), paths[int(selected)], planned_path(start, chunk, scale))
