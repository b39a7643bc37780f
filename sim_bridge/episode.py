"""The simulation side without ROS: seeded OGBench episodes, chunk execution, the sim clock.

`EpisodeRunner` does to the env what `trainer.evaluation.run_episode` does (episode i of base seed
S resets with seed S + i, chunks are stepped by trainer/rollout.py, the episode ends at
terminated/truncated, success = the last step's info['success']), only with `clip=True`: actions
off the wire are cast to the env's dtype and clipped, the identity on the policy's own chunks. So
ROS lockstep evaluation and in-process evaluation step the env identically.

Sim clock: `stamp_ns` = MuJoCo time of the state plus an offset that carries over from episode to
episode, so stamps never repeat and a chunk answering an old episode's state is always stale.

The robot's view (`RobotState`): what the bridge publishes in standard messages as a robot's drivers would
(joint_states under the arm's own joint names, the effector and cube poses, the gripper): OGBench's own raw
quantities (`compute_ob_info`, the numbers its observation vector is computed from), so the observation
spec `standard` rebuilds that vector exactly (preflow_ros/interface/observation_spec.py).
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from preflow_ros.interface.conversions import NS
from preflow_ros.interface.labels import action_labels, num_cubes, observation_labels
from trainer.envs import make_env, mujoco_model_data, parse_env_name
from trainer.rollout import chunk_steps


@dataclass
class StepResult:
    stamp_ns: int
    obs: np.ndarray
    reward: float
    done: bool
    qpos: np.ndarray  # the robot joints after the step (EpisodeRunner.joint_names order)
    qvel: np.ndarray
    action: np.ndarray | None = None   # the action applied (after clipping to the action space)
    start_stamp_ns: int | None = None  # stamp of the state it was applied in
    robot: RobotState | None = None    # the effector, gripper and cubes after the step (manipulation envs)


@dataclass
class RobotState:
    """OGBench manipulation's raw state in world coordinates (metres, unit quaternions w, x, y, z)."""

    effector_pos: np.ndarray         # (3,) the gripper's pinch point
    effector_quat: np.ndarray        # (4,) its orientation, whose yaw OGBench observes
    gripper_opening: float           # 0 closed .. 1 open
    gripper_contact: float           # 0 .. 1: the pad's contact force / 50 N, clipped
    cubes: list[tuple[np.ndarray, np.ndarray]]   # (position, quaternion) per cube


@dataclass
class EpisodeOutcome:
    episode: int
    seed: int
    success: bool
    ret: float
    length: int
    reason: str  # terminated | truncated | reset

    def as_event(self, task: str, stamp_ns: int) -> dict:
        return {"event": "end", "episode": self.episode, "seed": self.seed, "task": task, "success": self.success,
                "return": self.ret, "length": self.length, "reason": self.reason, "stamp_ns": stamp_ns}


def _robot_joints(model) -> list[tuple[str, int, int]]:
    """(name, qpos address, dof address) of every hinge/slide joint: the robot's real joints, named as the
    robot's own description names them (`shoulder_pan_joint`: MuJoCo's attachment prefixes such as `ur5e/`
    dropped). Free joints are the objects (cubes), not the robot."""
    import mujoco

    kinds = {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}  # mujoco enums != numpy ints
    return [(model.joint(j).name.rpartition("/")[2], int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j]))
            for j in range(model.njnt) if int(model.jnt_type[j]) in kinds]


PINCH_SITE = "ur5e/robotiq/pinch"  # OGBench manipulation's effector point (ManipSpaceEnv._pinch_site_id)


def _robot_state(env, data, cubes: int) -> RobotState | None:
    """The raw state OGBench builds its observation from; None outside its manipulation envs."""
    unwrapped = env.unwrapped
    if data is None or not hasattr(unwrapped, "compute_ob_info"):
        return None
    from ogbench.manipspace import lie

    info = unwrapped.compute_ob_info()
    site = unwrapped._model.site(PINCH_SITE).id
    quat = lie.SO3.from_matrix(data.site_xmat[site].reshape(3, 3)).wxyz  # OGBench takes the effector yaw from it
    return RobotState(info["proprio/effector_pos"], np.asarray(quat, dtype=np.float64),
                      float(info["proprio/gripper_opening"][0]), float(info["proprio/gripper_contact"][0]),
                      [(info[f"privileged/block_{i}_pos"], info[f"privileged/block_{i}_quat"]) for i in range(cubes)])


class EpisodeRunner:
    def __init__(self, env_name: str, base_seed: int = 0):
        self.task = parse_env_name(env_name).name
        self.env = make_env(self.task)
        self.base_seed = base_seed
        self.obs_dim = int(self.env.observation_space.shape[0])
        self.action_dim = int(self.env.action_space.shape[0])
        self.dt_ns = round(float(getattr(self.env.unwrapped, "_control_timestep", None)
                                 or self.env.unwrapped.dt) * NS)
        self.labels = observation_labels(self.task, self.obs_dim)
        # physical units per unit of normalised action (OGBench manipulation's action_range): the twist scale
        self.action_scale = np.asarray(getattr(self.env.unwrapped, "action_high", np.ones(self.action_dim)),
                                       dtype=np.float64)
        self.action_labels = action_labels(self.task, self.action_dim)
        self._model, self._data = mujoco_model_data(self.env)
        self._joints = _robot_joints(self._model) if self._model is not None else []
        self.num_cubes = num_cubes(self.task)
        self.episode = -1          # index of the current episode; -1 before the first
        self.seed = None
        self.active = False
        self._offset_ns = 0
        self._steps = 0
        self.ret, self.length, self.success = 0.0, 0, False
        self.end_reason = "reset"
        self.obs = None

    # ---- clock ----
    def _physics_ns(self) -> int:
        if self._data is not None:
            return round(float(self._data.time) * NS)
        return self._steps * self.dt_ns  # envs without MuJoCo data: count control steps

    @property
    def stamp_ns(self) -> int:
        return self._offset_ns + self._physics_ns()

    # ---- episodes ----
    def start(self) -> dict:
        """Reset into the next episode (seed = base seed + episode index); returns the start event."""
        if self.episode >= 0:
            self._offset_ns = self.stamp_ns + self.dt_ns  # next episode's clock starts after this one's end
        self.episode += 1
        self.seed = self.base_seed + self.episode
        self._steps = 0
        self.obs, _ = self.env.reset(seed=self.seed)
        self.ret, self.length, self.success, self.active = 0.0, 0, False, True
        self.end_reason = "reset"
        return {"event": "start", "episode": self.episode, "seed": self.seed, "task": self.task,
                "stamp_ns": self.stamp_ns, "dt_ns": self.dt_ns}

    def step(self, action: np.ndarray) -> StepResult:
        """One action (the realtime bridge's tick)."""
        return self.execute([action])[0]

    def execute(self, actions: Iterable[np.ndarray]) -> list[StepResult]:
        """Step the chunk's actions in order; stops at the end of the episode (the rest is dropped)."""
        results, start_ns = [], self.stamp_ns
        for step in chunk_steps(self.env, actions, clip=True):
            self.obs = step.obs
            self._steps += 1
            self.length += 1
            self.ret += step.reward
            self.success = step.success
            if step.done:
                self.active = False
                self.end_reason = "terminated" if step.terminated else "truncated"
            results.append(StepResult(self.stamp_ns, step.obs, step.reward, step.done, *self.joint_state(),
                                      step.action, start_ns, self.robot_state()))
            start_ns = self.stamp_ns
        return results

    def outcome(self, reason: str | None = None) -> EpisodeOutcome:
        return EpisodeOutcome(self.episode, self.seed, self.success, self.ret, self.length,
                              reason or self.end_reason)

    def abort(self) -> EpisodeOutcome:
        """End the current episode early (the reset service); success is what the env says now."""
        self.active = False
        return self.outcome("reset")

    @property
    def joint_names(self) -> list[str]:
        return [n for n, _, _ in self._joints]

    def robot_state(self) -> RobotState | None:
        return _robot_state(self.env, self._data, self.num_cubes)

    def initial_step(self) -> StepResult:
        """The state an episode starts in, as a step without reward or action (what the bridge publishes first)."""
        return StepResult(self.stamp_ns, self.obs, 0.0, False, *self.joint_state(), robot=self.robot_state())

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions, velocities) of the robot joints now."""
        if self._data is None:
            return np.zeros(0), np.zeros(0)
        pos = np.array([self._data.qpos[q] for _, q, _ in self._joints])
        vel = np.array([self._data.qvel[d] for _, _, d in self._joints])
        return pos, vel
