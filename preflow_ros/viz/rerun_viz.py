"""Rerun recordings of PReFlow decisions: the MuJoCo scene, the K proposal paths, the refined chunk, Q.

    export_episode(read_episode("bags/sample/episode_0000.mcap"), "episode.rrd")  # `preflow replay --rrd`

    view = LiveView("file", "run.rrd", task="cube-single-play-singletask-task1-v0")  # the policy node's
    view.on_event({"event": "start", "episode": 0, "seed": 0, "stamp_ns": 0, "dt_ns": 50_000_000})
    view.on_decision(stamp_ns, obs, decision, latency_ms=3.1)      # one per chunk
    view.on_reward(-1.0)                                           # one per env step
    view.close()

The logging is a handful of functions over a `rerun.RecordingStream` and a
`mujoco_scene.TaskScene` (`log_scene`, `log_pose`, `log_decision`, `log_step_reward`, `log_event`);
`export_episode` drives them from a bag (the motion re-simulated from the seed), `LiveView` from the
node's callbacks (the pose approximated from each observation). Paths, colours and the layout are
`preflow_ros.viz.rerun_view`; the layout travels inside the recording. Live mode connects to a viewer
started on this machine (`rerun --bind 127.0.0.1`); nothing here listens on a port.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from preflow_ros.interface.conversions import DEFAULT_DT_NS
from preflow_ros.viz import rerun_view as rv
from preflow_ros.viz.decision_paths import decision_paths, planned_path
from preflow_ros.viz.mujoco_scene import TaskScene, scene_for_task
from trainer.errors import ConfigError

DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
MODES = ("off", "live", "file")


def open_stream(mode: str, path: str | Path | None = None, url: str | None = None,
                recording_id: str | None = None, application_id: str = "preflow"):
    """A recording stream that writes an .rrd (`file`) or streams to a viewer (`live`), with the layout."""
    import rerun as rr

    if mode not in ("live", "file"):
        raise ConfigError(f"rerun mode must be live or file, got {mode!r}")
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    layout = rv.blueprint()
    if mode == "file":
        if not path:
            raise ConfigError("rerun mode 'file' needs a path for the .rrd")
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(path), default_blueprint=layout)
    else:
        rec.connect_grpc(url or os.environ.get("RERUN_URL", DEFAULT_URL), default_blueprint=layout)
    return rec


def set_time(rec, step: int, time_ns: int, sim_ns: int | None = None) -> None:
    rec.set_time(rv.DEFAULT_TIMELINE, sequence=int(step))
    rec.set_time("time", timestamp=np.datetime64(int(time_ns), "ns"))
    if sim_ns is not None:
        rec.set_time("sim_time", duration=np.timedelta64(int(sim_ns), "ns"))


# ---- the scene ----
def _entity(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name) or "unnamed"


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


def _body_path(ts: TaskScene, body: int) -> str:
    """world/scene/robot/<body> for the arm and gripper, world/scene/objects/<body> for the rest."""
    group = rv.ROBOT if body in ts.scene.robot_bodies else rv.OBJECTS
    return f"{group}/{_entity(ts.scene.body_names[body])}"


def log_scene(rec, ts: TaskScene) -> None:
    """The visual geoms, once, as static data (each under its body, which `log_pose` moves)."""
    import rerun as rr

    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # MuJoCo is z-up
    for i, g in enumerate(ts.scene.geoms):
        path = f"{_body_path(ts, g.body)}/geom_{i:03d}"
        rec.log(path, rr.Transform3D(translation=g.pos, quaternion=g.quat_xyzw), static=True)
        rec.log(path, _shape(g), static=True)
    rec.log(rv.EFFECTOR, rr.Points3D([[0.0, 0.0, 0.0]], radii=[-4.0], colors=[rv.EFFECTOR_RGBA]), static=True)


def log_pose(rec, ts: TaskScene, qpos: np.ndarray) -> np.ndarray | None:
    """Pose every body for `qpos` at the current time; returns the gripper position (or None)."""
    import rerun as rr

    xpos, xquat, eff = ts.scene.poses(qpos)
    for b in sorted({g.body for g in ts.scene.geoms}):
        rec.log(_body_path(ts, b), rr.Transform3D(translation=xpos[b], quaternion=xquat[b]))
    if eff is not None:
        rec.log(rv.EFFECTOR, rr.Transform3D(translation=eff))
    return eff


def log_trail(rec, points: list[np.ndarray]) -> None:
    import rerun as rr

    if len(points) > 1:
        rec.log(rv.TRAIL, rr.LineStrips3D([np.asarray(points)], colors=[rv.TRAIL_RGBA], radii=[rv.TRAIL_RADIUS]))


# ---- one decision ----
def describe_decision(q: np.ndarray, selected: int, shift_mm: float, refinement_norm: float,
                      header: str = "") -> str:
    """The decision in words (markdown): which proposal, by how much, and what refinement changed."""
    k = len(q)
    order = np.argsort(-q)
    rank = int(np.flatnonzero(order == selected)[0]) + 1
    lines = [f"### {header}" if header else "", ""]
    if k == 1:
        lines.append(f"**K = 1**: one proposal, nothing to choose from. Q = {q[0]:.2f}.")
    else:
        best = int(order[0])
        if selected == best:
            runner_up = int(order[1])
            pick = (f"The critic picked **proposal {selected}** of {k}, the best: Q = {q[selected]:.2f}, "
                    f"ahead of proposal {runner_up} ({q[runner_up]:.2f}) by **{q[selected] - q[runner_up]:.2f}**.")
        else:
            pick = (f"The policy picked **proposal {selected}** of {k}, ranked {rank} by the critic: "
                    f"Q = {q[selected]:.2f}, best was proposal {best} ({q[best]:.2f}).")
        lines += [pick, "",
                  f"Across the {k} proposals Q runs from {q.min():.2f} to {q.max():.2f} "
                  f"(spread {q.max() - q.min():.2f}, mean {q.mean():.2f})."]
    lines += ["", f"Refinement moved the chunk's end point by **{shift_mm:.1f} mm** "
                  f"(|δ·y| = {refinement_norm:.3f} in action units).", "",
              "Paths: each proposal light→deep blue by its Q in this decision, **orange** the pick, "
              "**green** the refined chunk that was sent; from a bag, **magenta** where the gripper then "
              "went; grey the path so far."]
    return "\n".join(lines).strip() + "\n"


def _round_up(x: float) -> float:
    """The smallest 1, 2 or 5 times a power of ten that is >= x (0.1 for x <= 0)."""
    if x <= 0:
        return 0.1
    e = 10.0 ** np.floor(np.log10(x))
    return float(next(m * e for m in (1, 2, 5, 10) if m * e >= x * (1 - 1e-9)))


def log_decision(rec, proposals, q_values, selected: int, refinement, chunk, action_scale, effector=None,
                 latency_ms: float | None = None, executed=None, header: str = "") -> None:
    """Q bars, the decision text and metrics; with the gripper position, the K paths, the pick, the
    chunk sent and (replay) the path the gripper actually took during it."""
    import rerun as rr

    q = np.asarray(q_values, dtype=np.float64)
    proposals, selected = np.asarray(proposals), int(selected)
    scale = np.asarray(action_scale, dtype=np.float64)
    colors = rv.q_colors(q)
    for k in range(len(q)):  # a bar starts at its abscissa: k - 0.5 centres proposal k's bar on the tick k
        rec.log(f"{rv.Q_BARS}/k{k:02d}", rr.BarChart([q[k] - q.mean()], abscissa=[k - 0.5], color=colors[k]))
    rec.log(f"{rv.Q_BARS}/picked", rr.BarChart([q[selected] - q.mean()], abscissa=[selected - 0.5],
                                                color=rv.SELECTED_RGBA))
    # Two invisible bars at ±a round bound: the axis is symmetric about the mean and carries labels
    # (a plot spanning ±0.8 would label only its 0).
    bound = _round_up(1.05 * float(np.abs(q - q.mean()).max()))
    rec.log(f"{rv.Q_BARS}/{rv.Q_AXIS_BARS}", rr.BarChart([bound, -bound], abscissa=[-0.5, -0.5], widths=[1e-6, 1e-6],
                                                          color=(255, 255, 255, 0)))
    origin = np.zeros(3)
    shift_mm = 1000 * float(np.linalg.norm(planned_path(origin, chunk, scale)[-1] -
                                           planned_path(origin, proposals[selected], scale)[-1]))
    refinement_norm = float(np.linalg.norm(refinement))
    rec.log(rv.DECISION, rr.TextDocument(describe_decision(q, selected, shift_mm, refinement_norm, header),
                                         media_type="text/markdown"))
    rec.log(rv.Q_PICKED, rr.Scalars(float(q[selected])))
    rec.log(rv.Q_SPREAD, rr.Scalars(float(q.max() - q.min())))
    rec.log(rv.REFINEMENT_NORM, rr.Scalars(refinement_norm))
    rec.log(rv.REFINEMENT_SHIFT, rr.Scalars(shift_mm))
    if latency_ms is not None and np.isfinite(latency_ms):
        rec.log(rv.LATENCY, rr.Scalars(float(latency_ms)))
    if effector is None:
        return
    dp = decision_paths(effector, proposals, q, selected, chunk, scale)
    order = dp.draw_order
    rec.log(rv.PROPOSALS, rr.LineStrips3D([dp.proposals[k] for k in order], colors=dp.colors[order],
                                          radii=[rv.PROPOSAL_RADIUS] * len(dp.proposals)))
    rec.log(rv.SELECTED, rr.LineStrips3D([dp.selected], colors=[rv.SELECTED_RGBA], radii=[rv.SELECTED_RADIUS]))
    rec.log(rv.REFINED, rr.LineStrips3D([dp.sent], colors=[rv.REFINED_RGBA], radii=[rv.REFINED_RADIUS]))
    n = len(dp.sent) - 1
    rec.log(rv.WAYPOINTS, rr.Points3D(np.vstack([dp.selected[1:], dp.sent[1:]]), radii=[-3.0],
                                      colors=[rv.SELECTED_RGBA] * n + [rv.REFINED_RGBA] * n))
    if executed is not None and len(executed) > 1:
        rec.log(rv.EXECUTED, rr.LineStrips3D([np.asarray(executed)], colors=[rv.EXECUTED_RGBA],
                                             radii=[rv.EXECUTED_RADIUS]))
    else:
        rec.log(rv.EXECUTED, rr.Clear(recursive=False))


def log_step_reward(rec, reward: float, ret: float, success: bool | None = None) -> None:
    import rerun as rr

    rec.log(rv.REWARD, rr.Scalars(float(reward)))
    rec.log(rv.RETURN, rr.Scalars(float(ret)))
    if success is not None:
        rec.log(rv.SUCCESS, rr.Scalars(float(success)))


def _series_styles(rec, success_at_end_only: bool = False) -> None:
    """Names and colours of the plotted series (static). The live node learns success only from the
    end event: there it is one point per episode, from a bag one value per step."""
    import rerun as rr

    styles = {rv.RETURN: ((60, 60, 60, 255), "return"), rv.REWARD: ((120, 120, 120, 255), "reward"),
              rv.SUCCESS: ((0, 168, 60, 255), "success (1 = cube on target)"),
              rv.Q_PICKED: (rv.SELECTED_RGBA, "Q of the pick"), rv.Q_SPREAD: ((16, 62, 158, 255), "max − min Q"),
              rv.REFINEMENT_SHIFT: (rv.REFINED_RGBA, "end point moved (mm)"),
              rv.REFINEMENT_NORM: (rv.REFINED_RGBA, "|δ·y|"), rv.LATENCY: ((90, 90, 90, 255), "obs → chunk (ms)")}
    for path, (color, name) in styles.items():
        if path == rv.SUCCESS and success_at_end_only:
            rec.log(path, rr.SeriesPoints(colors=[color], names=["success at the end"], markers=["diamond"],
                                          marker_sizes=[5.0]), static=True)
        else:
            rec.log(path, rr.SeriesLines(colors=[color], names=[name], widths=[2.0]), static=True)
    rec.log(f"{rv.RETURN.rsplit('/', 1)[0]}/final_return",
            rr.SeriesPoints(colors=[(200, 30, 160, 255)], names=["return at the end"], markers=["diamond"],
                            marker_sizes=[5.0]), static=True)


def episode_label(event: dict, outcome: dict | None = None) -> str:
    label = f"episode {event.get('episode', '?')} · seed {event.get('seed', '?')}"
    if outcome:
        verdict = "success" if outcome.get("success") else "failure"
        label += f" · {verdict} in {outcome.get('length', '?')} steps, return {outcome.get('return', '?')}"
    return label


def log_event(rec, event: dict) -> None:
    """An episode event as text; an episode start opens a lane in the `episode` view; an end logs
    the final return (the lane is relabelled with the outcome by the caller, at the start's time)."""
    import rerun as rr

    kind = event.get("event")
    text = ", ".join(f"{k}={v}" for k, v in event.items())
    rec.log(rv.EVENTS, rr.TextLog(text, level="WARN" if kind == "end" and not event.get("success") else "INFO"))
    if kind == "start":
        rec.log(rv.EPISODE, rr.StateChange(state=episode_label(event) + " · running"))
    elif kind == "end" and event.get("return") is not None:
        rec.log(f"{rv.RETURN.rsplit('/', 1)[0]}/final_return", rr.Scalars(float(event["return"])))


def log_episode_break(rec) -> None:
    """A gap in the per-step lines where a new episode starts (NaN: no line to the last episode's end)."""
    import rerun as rr

    for path in (rv.RETURN, rv.REWARD):
        rec.log(path, rr.Scalars(float("nan")))


def label_episode(rec, start_step: int, start: dict, end: dict) -> None:
    """Relabel a finished episode's lane (logged at its start step, so the whole lane says it)."""
    import rerun as rr

    rec.set_time(rv.DEFAULT_TIMELINE, sequence=int(start_step))
    rec.log(rv.EPISODE, rr.StateChange(state=episode_label(start, end)))


# ---- the policy node's view ----
class _Episode:
    """One served episode on the `step` timeline: where it starts, and its rewards so far."""

    def __init__(self, start: dict, start_step: int, dt_ns: int):
        self.start, self.start_step, self.dt_ns = start, start_step, dt_ns
        self.start_ns = int(start.get("stamp_ns") or 0)
        self.length: int | None = None     # known from the end event
        self.provisional = False           # opened by a decision, its start event still to come
        self.rewards, self.ret = 0, 0.0

    @property
    def full(self) -> bool:
        return self.length is not None and self.rewards >= self.length


class LiveView:
    """What the policy node calls, one method per callback; the node keeps `None` when Rerun is off.

    One recording holds every episode the node serves: `step` continues after the last episode
    (restarting at 0 would overwrite it), and each episode gets its lane in the `episode` view.
    Rewards are unstamped and may lag behind the next episode's start (rclpy takes one message per
    subscription per executor cycle): like the bag routing (`preflow_ros.bags.recording`), an ended
    episode takes rewards until it holds its `length`, later ones go to the next episode."""

    def __init__(self, mode: str, path: str | Path | None = None, url: str | None = None,
                 task: str | None = None, recording_id: str | None = None):
        import rerun as rr

        self.scene: TaskScene | None = None
        self.scene_error = None
        if task:
            try:  # built before the first decision: lazily it would compete with it for the GIL
                self.scene = scene_for_task(task)
            except Exception as e:  # noqa: BLE001 - no scene still leaves Q, text and metrics
                self.scene_error = f"no 3D scene for {task}: {e}"
        self.path, self.mode = (Path(path) if path else None), mode
        self.rec = open_stream(mode, path, url, recording_id)
        _series_styles(self.rec, success_at_end_only=True)
        if self.scene is not None:
            log_scene(self.rec, self.scene)
        if self.scene_error:
            self.rec.log(rv.EVENTS, rr.TextLog(self.scene_error, level="WARN"))
        self.episodes: list[_Episode] = []   # the current one last; earlier ones while rewards are due
        self.last_step, self.last_sim_ns = -1, None
        self.dt_ns = DEFAULT_DT_NS
        self.trail: list[np.ndarray] = []

    @property
    def current(self) -> _Episode | None:
        return self.episodes[-1] if self.episodes else None

    def _at(self, step: int, sim_ns: int | None = None) -> None:
        if step >= self.last_step:
            self.last_step, self.last_sim_ns = step, sim_ns if sim_ns is not None else self.last_sim_ns
        set_time(self.rec, step, time.time_ns(), sim_ns)

    def on_event(self, event: dict) -> None:
        import rerun as rr

        kind, ep = event.get("event"), self.current
        if kind == "start":
            self.dt_ns = int(event.get("dt_ns") or self.dt_ns)
            if ep is not None and ep.provisional:       # its decisions came first: this start names it
                ep.start, ep.provisional = dict(event), False
                ep.start_ns = int(event.get("stamp_ns") or ep.start_ns)
                self._at(ep.start_step, ep.start_ns)
            else:
                self._open(dict(event), int(event.get("stamp_ns") or 0))
            log_event(self.rec, event)
            return
        if ep is not None and kind == "end" and event.get("length") is not None:
            ep.length = int(event["length"])
            self._at(ep.start_step + ep.length, event.get("stamp_ns"))
        log_event(self.rec, event)
        if ep is not None and kind == "end":
            if event.get("success") is not None:
                self.rec.log(rv.SUCCESS, rr.Scalars(float(event["success"])))
            label_episode(self.rec, ep.start_step, ep.start, event)

    def _open(self, start: dict, start_ns: int, provisional: bool = False) -> _Episode:
        """A new episode after the current one (whose rewards are then counted up to its length)."""
        ep = self.current
        if ep is not None and ep.length is None:   # never ended (no end event): it takes no more rewards
            ep.length = ep.rewards
        after = ep.start_step + ep.length if ep is not None else -1
        new = _Episode({**start, "stamp_ns": start_ns}, max(self.last_step, after) + 1, self.dt_ns)
        new.provisional = provisional
        self.episodes = [e for e in self.episodes if not e.full] + [new]
        self.trail = []
        self._at(new.start_step, new.start_ns)
        if new.start_step > 0:
            log_episode_break(self.rec)
        return new

    def on_decision(self, stamp_ns: int, obs: np.ndarray, decision, latency_ms: float | None = None) -> None:
        """One decision: pose the scene from the observation, then the decision itself. A decision
        past the end of an ended episode opens the next one before its start event (which can
        arrive late: the node counts `late_episode_start`); that event then names it."""
        ep = self.current
        if ep is not None and ep.length is not None and int(stamp_ns) > ep.start_ns + ep.length * self.dt_ns:
            ep = self._open({"episode": "?", "seed": "?"}, int(stamp_ns), provisional=True)
        start_step = ep.start_step if ep is not None else 0
        start_ns = ep.start_ns if ep is not None else int(stamp_ns)
        step = start_step + max(0, round((int(stamp_ns) - start_ns) / self.dt_ns))
        self._at(step, stamp_ns)
        effector = None
        if self.scene is not None and (qpos := self.scene.qpos_from_obs(obs)) is not None:
            effector = log_pose(self.rec, self.scene, qpos)
            if effector is not None:
                self.trail.append(effector)
                log_trail(self.rec, self.trail)
        scale = self.scene.action_scale if self.scene is not None else np.full(3, 0.05)
        header = f"step {step - start_step} of episode {(ep.start if ep else {}).get('episode', '?')}"
        log_decision(self.rec, decision.proposals, decision.q_values, decision.selected, decision.refinement,
                     decision.chunk, scale, effector, latency_ms, header=header)

    def on_reward(self, reward: float) -> None:
        """One env step's reward: the k-th of an episode belongs to its step k."""
        while len(self.episodes) > 1 and self.episodes[0].full:
            self.episodes.pop(0)
        if not self.episodes:
            return
        ep = self.episodes[0]
        ep.rewards += 1
        ep.ret += float(reward)
        set_time(self.rec, ep.start_step + ep.rewards, time.time_ns(), ep.start_ns + ep.rewards * ep.dt_ns)
        log_step_reward(self.rec, reward, ep.ret)
        set_time(self.rec, self.last_step, time.time_ns(), self.last_sim_ns)   # back to the newest step

    def close(self) -> Path | None:
        """Flush and end the recording (an .rrd gets its footer); returns the file in file mode."""
        self.rec.flush()
        self.rec.disconnect()
        return self.path if self.mode == "file" else None


def open_live_view(mode: str, path: str | Path | None = None, url: str | None = None,
                   task: str | None = None) -> LiveView | None:
    """The node's view, or None for `off`."""
    if mode not in MODES:
        raise ConfigError(f"rerun mode must be one of {MODES}, got {mode!r}")
    return None if mode == "off" else LiveView(mode, path, url, task)


# ---- a recorded episode ----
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
    """Write one recorded episode (a `bags.reader.Episode`) to an .rrd. The scene's motion comes from
    re-simulating the episode's seed with its recorded chunks; the report says how closely the
    re-simulated observations match the recorded ones (0.0 for a lockstep episode). Without a
    recorded seed, cube scenes are posed from the observations at each decision instead."""
    from preflow_ros.viz.mujoco_scene import resimulate
    from trainer.envs import make_env

    if not ep.env:
        raise ConfigError(f"{ep.path}: the bag names no env/task, cannot rebuild the scene")
    env = env or make_env(ep.env)
    ts = scene_for_task(ep.env, env)
    seed = ep.episode.get("seed", ep.policy_seed)
    dt_ns = int(round(ep.chunk_dt * 1e9)) if ep.chunk_dt else DEFAULT_DT_NS
    start_sim = int(ep.episode.get("stamp_ns") or (ep.obs_stamp_ns[0] if len(ep.obs_stamp_ns) else 0))
    report = {"states": 0, "decisions": 0, "resim_obs_max_abs_diff": None, "notes": []}
    if seed is None:
        effectors = None
    else:
        rs = resimulate(env, int(seed), ep.chunks)
        effectors = [ts.scene.poses(q)[2] for q in rs.qpos]
    rec = open_stream("file", out, recording_id=Path(ep.path).name)
    _series_styles(rec)
    log_scene(rec, ts)
    if seed is None:
        report.update(_log_from_observations(rec, ts, ep, start_sim, dt_ns))
    else:
        steps = rs.decision_steps
        obs_dev = float(np.abs(rs.obs[steps] - ep.decision_obs()[: len(steps)]).max()) if len(steps) else 0.0
        times = _step_times(steps, ep.chunk_log_ns[: len(steps)], len(rs.qpos), dt_ns)
        _log_episode(rec, ts, ep, rs, effectors, times, start_sim, dt_ns)
        report.update(states=int(len(rs.qpos)), decisions=int(len(steps)), resim_obs_max_abs_diff=obs_dev,
                      notes=rs.notes)
    rec.flush()
    rec.disconnect()
    return {"rrd": str(out), **report}


def _log_events(rec, ep, times: np.ndarray, steps: np.ndarray, start_sim: int, dt_ns: int) -> None:
    """Each episode event at the step whose recorder time it falls on; the lane says the outcome."""
    for event in ep.events:
        i = int(min(np.searchsorted(times, event["log_ns"]), len(times) - 1))
        set_time(rec, int(steps[i]), int(event["log_ns"]), start_sim + int(steps[i]) * dt_ns)
        log_event(rec, {k: v for k, v in event.items() if k != "log_ns"})
    start = next((e for e in ep.events if e.get("event") == "start"), ep.episode)
    outcome = {**ep.outcome, **next((e for e in ep.events if e.get("event") == "end"), {})}
    label_episode(rec, 0, start, outcome if "success" in outcome else None)


def _log_episode(rec, ts: TaskScene, ep, rs, effectors, times: np.ndarray, start_sim: int, dt_ns: int) -> None:
    latency = ep.decision_latency_ms()
    steps = rs.decision_steps
    ends = list(steps[1:]) + [len(rs.qpos) - 1]
    decision_at = {int(s): i for i, s in enumerate(steps)}
    _log_events(rec, ep, times, np.arange(len(times)), start_sim, dt_ns)
    ret, trail = 0.0, []
    for t, qpos in enumerate(rs.qpos):
        set_time(rec, t, int(times[t]), start_sim + t * dt_ns)
        log_pose(rec, ts, qpos)
        trail.append(effectors[t])
        log_trail(rec, trail)
        if t > 0:
            ret += rs.rewards[t - 1]
            log_step_reward(rec, rs.rewards[t - 1], ret, bool(rs.success[t - 1]))
        i = decision_at.get(t)
        if i is not None:
            executed = effectors[t:int(ends[i]) + 1]
            log_decision(rec, ep.proposals[i], ep.q_values[i], int(ep.selected[i]), ep.refinement[i], ep.chunks[i],
                         ts.action_scale, effectors[t], float(latency[i]) if i < len(latency) else None,
                         executed=executed, header=f"step {t} · decision {i + 1} of {len(steps)}")


def _log_from_observations(rec, ts: TaskScene, ep, start_sim: int, dt_ns: int) -> dict:
    """No seed to re-simulate from: one approximate state per decision, from its observation."""
    latency = ep.decision_latency_ms()
    steps = np.maximum(0, np.round((ep.chunk_stamp_ns - start_sim) / dt_ns)).astype(np.int64)
    log_ns = ep.chunk_log_ns if len(ep.chunk_log_ns) else np.zeros(1, np.int64)
    _log_events(rec, ep, log_ns, steps if len(steps) else np.zeros(1, np.int64), start_sim, dt_ns)
    trail = []
    for i, (step, obs) in enumerate(zip(steps, ep.decision_obs())):
        set_time(rec, int(step), int(ep.chunk_log_ns[i]), int(ep.chunk_stamp_ns[i]))
        qpos = ts.qpos_from_obs(obs)
        effector = log_pose(rec, ts, qpos) if qpos is not None else None
        if effector is not None:
            trail.append(effector)
            log_trail(rec, trail)
        log_decision(rec, ep.proposals[i], ep.q_values[i], int(ep.selected[i]), ep.refinement[i], ep.chunks[i],
                     ts.action_scale, effector, float(latency[i]) if i < len(latency) else None,
                     header=f"step {int(step)} · decision {i + 1} of {len(steps)}")
    note = "no seed recorded: scene posed from observations (arm joints, cubes), not re-simulated"
    return {"states": len(steps), "decisions": len(steps), "notes": [note]}
