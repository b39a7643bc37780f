"""The MuJoCo scene of an OGBench env as data a viewer can draw: geoms, body poses, effector path.

Poses come from forward kinematics on a private `MjData` (`mj_kinematics` from a qpos), so
drawing never touches the simulation's own data: OGBench reads `site_xpos` when it applies the
next action, and refreshing it mid-episode would change the episode.

`scene_for_task(task)` is the one recipe from an env name to what a viewer needs: the MuJoCo model
(through `trainer.envs.mujoco_model_data`), the metres per unit of action, and the cube count.

`resimulate` rebuilds an episode's states from its seed and recorded chunks, stepping exactly as
`sim_bridge.episode.EpisodeRunner` does (trainer/rollout.py with `clip=True`: float32 actions,
clipped, chunk points in order, stop at terminated/truncated); lockstep episodes are deterministic,
so this is the episode's real motion.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from preflow_ros.interface.labels import num_cubes
from trainer.envs import mujoco_model_data
from trainer.errors import ConfigError
from trainer.rollout import chunk_steps

VISIBLE_GROUPS = (0, 1, 2)    # MuJoCo's viewer default: group 3+ are collision-only geoms here
EFFECTOR_SITES = ("ur5e/robotiq/pinch",)
MESH_CELL_M = 0.004           # vertex-clustering cell: UR5e visual meshes drop from ~390k to ~20k vertices
# OGBench cube envs: obs = [joint_pos(6), joint_vel(6), (effector-xyz_center)*10 (3), yaw cos/sin, gripper(2),
#                           per cube: (pos-xyz_center)*10 (3), quat wxyz (4), yaw cos/sin (2)]
CUBE_XYZ_CENTER, CUBE_XYZ_SCALE, CUBE_BLOCK_OFFSET, CUBE_BLOCK_STRIDE = np.array([0.425, 0.0, 0.0]), 10.0, 19, 9


@dataclass
class Geom:
    body: int
    kind: str                 # box | sphere | ellipsoid | capsule | cylinder | mesh
    pos: np.ndarray           # in the body frame
    quat_xyzw: np.ndarray
    rgba: np.ndarray          # uint8 (4,)
    size: np.ndarray          # MuJoCo geom_size
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    normals: np.ndarray | None = None


@dataclass
class Resim:
    qpos: np.ndarray               # (T+1, nq) state before each step and after the last
    rewards: np.ndarray            # (T,)
    success: np.ndarray            # (T,) info['success'] after each step
    obs: np.ndarray                # (T+1, D)
    decision_steps: np.ndarray     # (M,) env step index at which chunk i was decided
    notes: list[str] = field(default_factory=list)


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.asarray(q)[..., [1, 2, 3, 0]]


def _cluster_mesh(vertices: np.ndarray, faces: np.ndarray, cell: float):
    """Vertex clustering: merge vertices per `cell`-sized voxel, drop collapsed/duplicate faces.
    Crude but fast and dependency-free; the viewer needs the arm's silhouette, not CAD detail."""
    keys = np.floor(vertices / cell).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, inverse, vertices)
    merged /= counts[:, None]
    f = inverse[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    f = f[np.unique(np.sort(f, axis=1), axis=0, return_index=True)[1]]
    return merged.astype(np.float32), f.astype(np.uint32)


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_n)
    return (normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)).astype(np.float32)


class MujocoScene:
    """Geometry and kinematics of one MuJoCo model."""

    KINDS = {0: "plane", 2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box", 7: "mesh"}

    def __init__(self, model, mesh_cell: float = MESH_CELL_M):
        import mujoco

        self.model = model
        self.data = mujoco.MjData(model)   # ours alone; see the module docstring
        self.mesh_cell = mesh_cell
        self.body_names = [model.body(b).name or f"body_{b}" for b in range(model.nbody)]
        self.effector_site = next((model.site(s).id for s in EFFECTOR_SITES if self._has_site(s)), None)
        self.geoms = [g for g in (self._geom(i) for i in range(model.ngeom)) if g is not None]
        self.qpos0 = model.qpos0.copy()
        self.robot_bodies = self._subtree_of(int(model.site_bodyid[self.effector_site])) \
            if self.effector_site is not None else set()

    def _subtree_of(self, body: int) -> set[int]:
        """Every body under the same child of the world body as `body` (the robot, for the effector)."""
        parent = self.model.body_parentid

        def top(b: int) -> int:
            while b and parent[b] != 0:
                b = int(parent[b])
            return b

        root = top(body)
        return {b for b in range(1, self.model.nbody) if top(b) == root}

    def _has_site(self, name: str) -> bool:
        try:
            self.model.site(name)
            return True
        except KeyError:
            return False

    def _rgba(self, i: int) -> np.ndarray:
        m = self.model
        rgba = m.mat_rgba[m.geom_matid[i]] if m.geom_matid[i] >= 0 else m.geom_rgba[i]
        return (np.clip(rgba, 0, 1) * 255).astype(np.uint8)

    def _geom(self, i: int) -> Geom | None:
        m = self.model
        kind = self.KINDS.get(int(m.geom_type[i]))
        if kind is None or int(m.geom_group[i]) not in VISIBLE_GROUPS or m.geom_rgba[i][3] == 0:
            return None
        g = Geom(int(m.geom_bodyid[i]), kind, m.geom_pos[i].copy(), wxyz_to_xyzw(m.geom_quat[i]),
                 self._rgba(i), m.geom_size[i].copy())
        if kind == "plane":  # drawn as a thin box; size 0 means infinite in MuJoCo
            g.kind, g.size = "box", np.array([g.size[0] or 2.0, g.size[1] or 2.0, 0.0005])
            g.pos = g.pos - np.array([0.0, 0.0, 0.0005])
        if kind == "mesh":
            mid = int(m.geom_dataid[i])
            v0, nv, f0, nf = m.mesh_vertadr[mid], m.mesh_vertnum[mid], m.mesh_faceadr[mid], m.mesh_facenum[mid]
            g.vertices, g.faces = _cluster_mesh(m.mesh_vert[v0:v0 + nv].astype(np.float64),
                                                m.mesh_face[f0:f0 + nf].astype(np.int64), self.mesh_cell)
            g.normals = _vertex_normals(g.vertices, g.faces)
        return g

    def poses(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(body positions (nbody,3), body quaternions xyzw (nbody,4), effector position or None)."""
        import mujoco

        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        eff = self.data.site_xpos[self.effector_site].copy() if self.effector_site is not None else None
        return self.data.xpos.copy(), wxyz_to_xyzw(self.data.xquat.copy()), eff

    def qpos_from_cube_obs(self, obs: np.ndarray, num_cubes: int) -> np.ndarray:
        """Approximate qpos from an OGBench cube observation (live view, no sim state): the six arm
        joints and each cube's pose are in the vector; the gripper's fingers stay at rest."""
        import mujoco

        m, qpos = self.model, self.qpos0.copy()
        # int(): mujoco 4's enums do not compare equal to the numpy ints in jnt_type.
        hinges = [j for j in range(m.njnt) if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE)][:6]
        for k, j in enumerate(hinges):
            qpos[m.jnt_qposadr[j]] = obs[k]
        frees = [j for j in range(m.njnt) if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE)][:num_cubes]
        for i, j in enumerate(frees):
            base = CUBE_BLOCK_OFFSET + CUBE_BLOCK_STRIDE * i
            if base + 7 > len(obs):
                break
            adr = m.jnt_qposadr[j]
            qpos[adr:adr + 3] = obs[base:base + 3] / CUBE_XYZ_SCALE + CUBE_XYZ_CENTER
            qpos[adr + 3:adr + 7] = obs[base + 3:base + 7]
        return qpos


@dataclass
class TaskScene:
    """What a viewer needs of one task: geometry and kinematics, action scale, cubes in the obs."""
    task: str
    scene: MujocoScene
    action_scale: np.ndarray       # metres per unit of normalised action dims 0-2
    num_cubes: int

    def qpos_from_obs(self, obs: np.ndarray) -> np.ndarray | None:
        """An approximate state from an observation (cube tasks only; None otherwise)."""
        if not self.num_cubes:
            return None
        return self.scene.qpos_from_cube_obs(np.asarray(obs, dtype=np.float64), self.num_cubes)


def scene_for_task(task: str, env=None) -> TaskScene:
    """The scene of `task`, from `env` when the caller has one (else a fresh env, which takes seconds)."""
    import os

    if env is None:
        from trainer.envs import make_env

        os.environ.setdefault("MUJOCO_GL", "disable")  # geometry only: no GL context, no display needed
        env = make_env(task)
    model = mujoco_model_data(env)[0]
    if model is None:
        raise ConfigError(f"{task}: not a MuJoCo env, no scene to draw")
    return TaskScene(task, MujocoScene(model), action_position_scale(env), num_cubes(task))


def action_position_scale(env) -> np.ndarray:
    """Metres per unit of normalised action dims 0-2 (OGBench ManipSpaceEnv: action_range 0.05 m)."""
    u = env.unwrapped
    high, low = getattr(u, "action_high", None), getattr(u, "action_low", None)
    if high is None or low is None:
        return np.full(3, 0.05)
    return (np.asarray(high[:3]) - np.asarray(low[:3])) / 2.0


def resimulate(env, seed: int, chunks: np.ndarray) -> Resim:
    """Replay `chunks` from `env.reset(seed=seed)`; returns every state along the way."""
    data = mujoco_model_data(env)[1]
    ob, _ = env.reset(seed=int(seed))
    qpos, obs, rewards, success, decision_steps = [data.qpos.copy()], [ob], [], [], []
    done = False
    for chunk in chunks:
        if done:
            break
        decision_steps.append(len(rewards))
        for step in chunk_steps(env, chunk, clip=True):
            qpos.append(data.qpos.copy())
            obs.append(step.obs)
            rewards.append(step.reward)
            success.append(step.success)
            done = step.done
    notes = [] if len(decision_steps) == len(chunks) else \
        [f"episode ended after {len(decision_steps)} of {len(chunks)} recorded chunks"]
    return Resim(np.asarray(qpos), np.asarray(rewards), np.asarray(success, dtype=bool), np.asarray(obs),
                 np.asarray(decision_steps, dtype=np.int64), notes)
