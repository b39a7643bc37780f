"""Rerun view of PReFlow decisions: the MuJoCo scene, K proposal paths, the refined chunk, Q-values.

    viz = RerunLogger("file", "episode.rrd")          # or "live" (a viewer at RERUN_URL), or "off"
    viz.log_event({"event": "start", "task": "cube-single-play-singletask-task1-v0", "stamp_ns": 0,
                   "dt_ns": 50_000_000})
    viz.log_step(stamp_ns=..., obs=obs, decision=decision, latency_ms=3.1)   # what policy_node calls
    viz.close()

    export_episode(read_episode("bags/sample/episode_0000.mcap"), "episode.rrd")  # what `preflow replay --rrd` calls

Entities: `world/scene/<body>` (MuJoCo bodies with their visual geoms as meshes/boxes/spheres,
posed by forward kinematics), `world/effector/trail` (the path taken), `world/plan/proposals`
(the K behavior proposals' effector paths), `world/plan/selected` (the critic's pick, orange) and
`world/plan/refined` (selected + refinement = the chunk sent, green), `policy/q_values` (bar chart),
`metrics/...` (reward, return, success, Q, refinement size, latency), `events` (text log).
Timelines: `step` (env control steps since the episode start), `time` (the recorder's clock),
`sim_time` (header stamps). The blueprint is sent with the data, so a file opens laid out.
Live mode connects to a viewer you start on this machine (`rerun --bind 127.0.0.1`); nothing here
listens on a port.
"""
from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np

from preflow_ros.mujoco_scene import MujocoScene, planned_path

DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
PROPOSAL_RGBA, SELECTED_RGBA, REFINED_RGBA, TRAIL_RGBA = (120, 150, 200, 160), (255, 140, 0, 255), \
    (40, 200, 90, 255), (230, 60, 200, 255)
CUBE_DOMAINS = {"cube-single": 1, "cube-double": 2, "cube-triple": 3, "cube-quadruple": 4}


def blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="scene, proposals and refinement", origin="world"),
            rrb.Vertical(
                rrb.BarChartView(name="Q per proposal", origin="policy/q_values"),
                rrb.TimeSeriesView(name="reward / return / success", origin="metrics/episode"),
                rrb.TimeSeriesView(name="Q and refinement", origin="metrics/policy"),
                rrb.TimeSeriesView(name="latency (ms)", origin="metrics/latency"),
                rrb.TextLogView(name="events", origin="events"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


def _entity(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name) or "unnamed"


class RerunLogger:
    """Logs decisions and scene states to a Rerun recording; `mode='off'` makes every call a no-op."""

    def __init__(self, mode: str = "off", path: str | Path | None = None, url: str | None = None,
                 application_id: str = "preflow", recording_id: str | None = None):
        if mode not in ("off", "live", "file"):
            raise ValueError(f"rerun mode must be off, live or file, got {mode!r}")
        if mode == "file" and not path:
            raise ValueError("rerun mode 'file' needs a path for the .rrd")
        self.mode, self.path = mode, Path(path) if path else None
        self.scene: MujocoScene | None = None
        self.task: str | None = None
        self.num_cubes = 0
        self.action_scale = np.full(3, 0.05)
        self.episode_start_ns, self.dt_ns, self.step = 0, 50_000_000, 0
        self.step_offset, self.episodes_started = 0, 0   # `step` keeps counting across a run's episodes
        self.trail: list[np.ndarray] = []
        self._scene_thread: threading.Thread | None = None
        self.rec = None
        if mode != "off":
            import rerun as rr

            self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
            if mode == "file":
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self.rec.save(str(self.path), default_blueprint=blueprint())
            else:
                self.rec.connect_grpc(url or os.environ.get("RERUN_URL", DEFAULT_URL), default_blueprint=blueprint())

    @property
    def enabled(self) -> bool:
        return self.rec is not None

    # ---- scene ----
    def set_scene(self, model, action_scale=None, num_cubes: int = 0) -> None:
        """Use this MuJoCo model; its visual geoms are logged once, as static data."""
        if not self.enabled:
            return
        self.scene, self.num_cubes = MujocoScene(model), num_cubes
        if action_scale is not None:
            self.action_scale = np.asarray(action_scale, dtype=np.float64)
        self._log_geometry()

    def _scene_for_task(self, task: str) -> None:
        """Build the scene from the env name in the background: making an OGBench env takes seconds
        and the policy node's callbacks must not wait for it."""
        from trainer.envs import make_env, parse_env_name
        from preflow_ros.mujoco_scene import action_position_scale

        os.environ.setdefault("MUJOCO_GL", "disable")  # geometry only: no GL context, no display needed
        env = make_env(task)
        self.set_scene(env.unwrapped.model, action_position_scale(env),
                       CUBE_DOMAINS.get(parse_env_name(task).domain, 0))

    def _log_geometry(self) -> None:
        import rerun as rr

        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # MuJoCo is z-up
        for i, g in enumerate(self.scene.geoms):
            path = f"world/scene/{_entity(self.scene.body_names[g.body])}/geom_{i:03d}"
            self.rec.log(path, rr.Transform3D(translation=g.pos, quaternion=g.quat_xyzw), static=True)
            self.rec.log(path, _shape(g), static=True)

    def log_state(self, qpos: np.ndarray) -> np.ndarray | None:
        """Pose every body for `qpos` at the current time; returns the effector position."""
        import rerun as rr

        if not self.enabled or self.scene is None:
            return None
        xpos, xquat, eff = self.scene.poses(qpos)
        for b in sorted({g.body for g in self.scene.geoms}):
            self.rec.log(f"world/scene/{_entity(self.scene.body_names[b])}",
                         rr.Transform3D(translation=xpos[b], quaternion=xquat[b]))
        if eff is not None:
            self.trail.append(eff)
            self.rec.log("world/effector/trail", rr.LineStrips3D([np.asarray(self.trail)], colors=[TRAIL_RGBA],
                                                                radii=[0.002]))
        return eff

    # ---- time ----
    def set_time(self, step: int, time_ns: int, sim_ns: int | None = None) -> None:
        if not self.enabled:
            return
        self.step = int(step)
        self.rec.set_time("step", sequence=self.step)
        self.rec.set_time("time", timestamp=np.datetime64(int(time_ns), "ns"))
        if sim_ns is not None:
            self.rec.set_time("sim_time", duration=np.timedelta64(int(sim_ns), "ns"))

    # ---- what the policy node calls ----
    def log_event(self, event: dict) -> None:
        import rerun as rr

        if not self.enabled:
            return
        if event.get("event") == "start":
            self.episode_start_ns = int(event.get("stamp_ns") or 0)
            # One .rrd per node run holds every episode: continue the step timeline after the last
            # one instead of restarting at 0, where the new episode would overwrite the old.
            self.step_offset = self.step + 1 if self.episodes_started else 0
            self.episodes_started += 1
            self.dt_ns = int(event.get("dt_ns") or self.dt_ns)
            self.trail = []
            task = event.get("task")
            if task and self.scene is None and self._scene_thread is None:
                self._scene_thread = threading.Thread(target=self._scene_for_task, args=(task,), daemon=True)
                self._scene_thread.start()
        text = ", ".join(f"{k}={v}" for k, v in event.items())
        level = "INFO" if event.get("event") != "end" or event.get("success") else "WARN"
        self.rec.log("events", rr.TextLog(text, level=level))
        if event.get("event") == "end":
            for key in ("success", "return"):
                if event.get(key) is not None:
                    self.rec.log(f"metrics/episode/{key}", rr.Scalars(float(event[key])))

    def log_step(self, stamp_ns: int, obs: np.ndarray, decision, latency_ms: float | None = None,
                 qpos: np.ndarray | None = None, time_ns: int | None = None) -> None:
        """One decision: pose the scene (from `qpos`, else approximated from a cube observation),
        draw the K proposal paths, the selected one and the refined chunk, Q-values and latency."""
        if not self.enabled:
            return
        import time

        step = self.step_offset + max(0, round((int(stamp_ns) - self.episode_start_ns) / self.dt_ns))
        self.set_time(step, time_ns if time_ns is not None else time.time_ns(), int(stamp_ns))
        if qpos is None and self.scene is not None and self.num_cubes:
            qpos = self.scene.qpos_from_cube_obs(np.asarray(obs, dtype=np.float64), self.num_cubes)
        effector = self.log_state(qpos) if qpos is not None else None
        self.log_decision(decision.proposals, decision.q_values, int(decision.selected), decision.refinement,
                          decision.chunk, effector, latency_ms)

    def log_decision(self, proposals, q_values, selected: int, refinement, chunk, effector=None,
                     latency_ms: float | None = None) -> None:
        import rerun as rr

        if not self.enabled:
            return
        q = np.asarray(q_values, dtype=np.float64)
        self.rec.log("policy/q_values", rr.BarChart(q.astype(np.float32)))
        self.rec.log("metrics/policy/q_selected", rr.Scalars(float(q[selected])))
        self.rec.log("metrics/policy/q_spread", rr.Scalars(float(q.max() - q.min())))
        self.rec.log("metrics/policy/refinement_norm", rr.Scalars(float(np.linalg.norm(refinement))))
        if latency_ms is not None and np.isfinite(latency_ms):
            self.rec.log("metrics/latency/chunk_ms", rr.Scalars(float(latency_ms)))
        if effector is None:
            return
        paths = [planned_path(effector, p, self.action_scale) for p in proposals]
        labels = [f"k={k} Q={q[k]:.2f}" for k in range(len(paths))]
        self.rec.log("world/plan/proposals", rr.LineStrips3D(paths, colors=[PROPOSAL_RGBA] * len(paths),
                                                             radii=[0.0015] * len(paths), labels=labels))
        self.rec.log("world/plan/selected", rr.LineStrips3D([paths[selected]], colors=[SELECTED_RGBA], radii=[0.003],
                                                            labels=[f"selected k={selected}"]))
        self.rec.log("world/plan/refined", rr.LineStrips3D([planned_path(effector, chunk, self.action_scale)],
                                                           colors=[REFINED_RGBA], radii=[0.003],
                                                           labels=["refined (sent)"]))

    def log_reward(self, reward: float, ret: float, success: bool) -> None:
        import rerun as rr

        if not self.enabled:
            return
        self.rec.log("metrics/episode/reward", rr.Scalars(float(reward)))
        self.rec.log("metrics/episode/return", rr.Scalars(float(ret)))
        self.rec.log("metrics/episode/success", rr.Scalars(float(success)))

    def close(self) -> Path | None:
        """Flush and end the recording (an .rrd gets its footer); returns the file in file mode."""
        if not self.enabled:
            return None
        if self._scene_thread is not None:
            self._scene_thread.join(timeout=30)
        self.rec.flush()
        self.rec.disconnect()
        self.rec = None
        return self.path if self.mode == "file" else None


def _shape(g):
    import rerun as rr

    color = [g.rgba]
    if g.kind == "mesh":
        return rr.Mesh3D(vertex_positions=g.vertices, triangle_indices=g.faces, vertex_normals=g.normals,
                         albedo_factor=g.rgba)
    if g.kind == "box":
        return rr.Boxes3D(half_sizes=[g.size[:3]], colors=color, fill_mode="solid")
    if g.kind == "sphere":
        return rr.Ellipsoids3D(half_sizes=[[g.size[0]] * 3], colors=color, fill_mode="solid")
    if g.kind == "ellipsoid":
        return rr.Ellipsoids3D(half_sizes=[g.size[:3]], colors=color, fill_mode="solid")
    if g.kind == "capsule":  # MuJoCo: centred, half-length size[1]; Rerun: starts at the origin along +z
        return rr.Capsules3D(lengths=[2 * g.size[1]], radii=[g.size[0]], translations=[[0, 0, -g.size[1]]],
                             colors=color, fill_mode="solid")
    return rr.Cylinders3D(lengths=[2 * g.size[1]], radii=[g.size[0]], colors=color, fill_mode="solid")


def _step_times(decision_steps: np.ndarray, decision_ns: np.ndarray, n_states: int, dt_ns: int) -> np.ndarray:
    """Recorder-clock time of every env state: decisions carry their own, steps between them are
    interpolated, steps after the last decision advance by the control period."""
    steps = np.arange(n_states)
    if len(decision_steps) == 0:
        return steps * dt_ns
    times = np.interp(steps, decision_steps, decision_ns.astype(np.float64))
    after = steps > decision_steps[-1]
    times[after] = decision_ns[-1] + (steps[after] - decision_steps[-1]) * dt_ns
    return times.astype(np.int64)


def export_episode(ep, out: str | Path, env=None) -> dict:
    """Write one recorded episode (a `bag_reader.Episode`) to an .rrd. The scene's motion comes from
    re-simulating the episode's seed with its recorded chunks; the report says how closely the
    re-simulated observations match the recorded ones (0.0 for a lockstep episode). Without a
    recorded seed, cube scenes are posed from the observations at each decision instead."""
    from trainer.envs import make_env, parse_env_name
    from preflow_ros.mujoco_scene import action_position_scale, resimulate

    if not ep.env:
        raise ValueError(f"{ep.path}: the bag names no env/task, cannot rebuild the scene")
    env = env or make_env(ep.env)
    seed = ep.episode.get("seed", ep.policy_seed)
    viz = RerunLogger("file", out, recording_id=f"{Path(ep.path).name}")
    viz.set_scene(env.unwrapped.model, action_position_scale(env), CUBE_DOMAINS.get(parse_env_name(ep.env).domain, 0))
    dt_ns = int(round((ep.chunk_dt or 0.05) * 1e9))
    start_sim = int(ep.episode.get("stamp_ns") or (ep.obs_stamp_ns[0] if len(ep.obs_stamp_ns) else 0))
    report = {"states": 0, "decisions": 0, "resim_obs_max_abs_diff": None, "notes": []}
    if seed is None:
        report.update(_log_from_observations(viz, ep, start_sim, dt_ns))
    else:
        rs = resimulate(env, int(seed), ep.chunks)
        steps = rs.decision_steps
        obs_dev = float(np.abs(rs.obs[steps] - ep.decision_obs()[: len(steps)]).max()) if len(steps) else 0.0
        times = _step_times(steps, ep.chunk_log_ns[: len(steps)], len(rs.qpos), dt_ns)
        _log_episode(viz, ep, rs, times, start_sim, dt_ns)
        report.update(states=int(len(rs.qpos)), decisions=int(len(steps)), resim_obs_max_abs_diff=obs_dev,
                      notes=rs.notes)
    return {"rrd": str(viz.close()), **report}


def _log_events(viz: RerunLogger, ep, times: np.ndarray, start_sim: int, dt_ns: int) -> None:
    """Each episode event at the step whose recorder time it falls on."""
    for event in ep.events:
        t = int(min(np.searchsorted(times, event["log_ns"]), len(times) - 1))
        viz.set_time(t, int(event["log_ns"]), start_sim + t * dt_ns)
        viz.log_event({k: v for k, v in event.items() if k != "log_ns"})


def _log_episode(viz: RerunLogger, ep, rs, times: np.ndarray, start_sim: int, dt_ns: int) -> None:
    latency = ep.decision_latency_ms()
    decision_at = {int(s): i for i, s in enumerate(rs.decision_steps)}
    _log_events(viz, ep, times, start_sim, dt_ns)
    ret = 0.0
    for t, qpos in enumerate(rs.qpos):
        viz.set_time(t, int(times[t]), start_sim + t * dt_ns)
        effector = viz.log_state(qpos)
        if t > 0:
            ret += rs.rewards[t - 1]
            viz.log_reward(rs.rewards[t - 1], ret, bool(rs.success[t - 1]))
        i = decision_at.get(t)
        if i is not None:
            viz.log_decision(ep.proposals[i], ep.q_values[i], int(ep.selected[i]), ep.refinement[i], ep.chunks[i],
                             effector, float(latency[i]) if i < len(latency) else None)


def _log_from_observations(viz: RerunLogger, ep, start_sim: int, dt_ns: int) -> dict:
    """No seed to re-simulate from: one approximate state per decision, from its observation."""
    latency = ep.decision_latency_ms()
    steps = np.maximum(0, np.round((ep.chunk_stamp_ns - start_sim) / dt_ns)).astype(np.int64)
    _log_events(viz, ep, ep.chunk_log_ns if len(ep.chunk_log_ns) else np.zeros(1, np.int64), start_sim, dt_ns)
    for i, (step, obs) in enumerate(zip(steps, ep.decision_obs())):
        viz.set_time(int(step), int(ep.chunk_log_ns[i]), int(ep.chunk_stamp_ns[i]))
        qpos = viz.scene.qpos_from_cube_obs(obs, viz.num_cubes) if viz.num_cubes else None
        effector = viz.log_state(qpos) if qpos is not None else None
        viz.log_decision(ep.proposals[i], ep.q_values[i], int(ep.selected[i]), ep.refinement[i], ep.chunks[i],
                         effector, float(latency[i]) if i < len(latency) else None)
    note = "no seed recorded: scene posed from observations (arm joints, cubes), not re-simulated"
    return {"states": len(steps), "decisions": len(steps), "notes": [note]}
