"""The Rerun recordings read back: the layout that travels in the file (default timeline `step`,
the two 3D views with their eyes, Q bars, the episode lane, one plot per scale) and what the policy
node's view logs (K bars with the pick marked, episodes separated on `step`, the decision in words).
Real .rrd files, read with Rerun's own chunk reader."""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

TASK = "cube-single-play-singletask-task1-v0"


def read_rrd(path: str | Path, blueprint: bool = False) -> dict[str, list[dict]]:
    """entity path -> rows (component name -> Python value; `step` when logged on it), in file order."""
    import pyarrow as pa
    import rerun.chunk as rc

    reader = rc.RrdReader(str(path))
    stream = reader.stream(store=reader.blueprints()[0]) if blueprint else reader.stream()
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in stream.to_chunks():
        rb = chunk.to_record_batch()
        names = [n for n in rb.schema.names
                 if n != "rerun.controls.RowId" and not pa.types.is_timestamp(rb.schema.field(n).type)]
        columns = {n: rb.column(n).to_pylist() for n in names}
        for i in range(rb.num_rows):
            rows[chunk.entity_path].append({n: columns[n][i] for n in names})
    return rows


def _values(row: dict, component: str):
    """A component's values (tensors flattened to their buffer)."""
    v = row[component]
    return v[0]["buffer"] if isinstance(v, list) and v and isinstance(v[0], dict) and "buffer" in v[0] else v


def _views(layout: dict) -> dict[str, dict]:
    """Blueprint view name -> its rows merged (class, origin, and its eye/axis/legend entities)."""
    views = {}
    for path, rows in layout.items():
        if path.count("/") == 2 and path.startswith("/view/"):
            merged = {k: v for r in rows for k, v in r.items() if v is not None}
            extra = {p[len(path) + 1:]: {k: v for r in rs for k, v in r.items() if v is not None}
                     for p, rs in layout.items() if p.startswith(path + "/")}
            views[merged["ViewBlueprint:display_name"][0]] = {**merged, **extra}
    return views


@pytest.mark.unit
def test_blueprint_sets_step_timeline_eyes_and_one_plot_per_scale(tmp_path):
    from preflow_ros.viz import rerun_view as rv
    from preflow_ros.viz.rerun_viz import open_stream

    rec = open_stream("file", tmp_path / "layout.rrd")
    rec.flush()
    rec.disconnect()
    layout = read_rrd(tmp_path / "layout.rrd", blueprint=True)
    time_panel = {k: v for r in layout["/time_panel"] for k, v in r.items() if v is not None}
    assert time_panel["TimePanelBlueprint:timeline"] == ["step"]     # not the wall clock
    views = _views(layout)
    kinds = {name: v["ViewBlueprint:class_identifier"][0] for name, v in views.items()}
    assert sorted(kinds.values()) == sorted(["3D", "3D", "BarChart", "StateTimeline", "TextDocument", "TextLog"]
                                            + ["TimeSeries"] * 7)
    workspace = views["workspace: arm, cube, target and the plans"]
    eye = workspace["EyeControls3D"]
    assert eye["EyeControls3D:position"][0] == pytest.approx(rv.WORKSPACE_EYE)          # float32 in the file
    assert eye["EyeControls3D:look_target"][0] == pytest.approx(rv.WORKSPACE_TARGET)
    close_up = views["close-up at the gripper (arm hidden)"]
    assert close_up["ViewBlueprint:space_origin"] == [rv.EFFECTOR]       # the gripper's frame: it follows
    query = close_up["ViewContents"]["ViewContents:query"]
    assert f"- /{rv.ROBOT}/**" in query and "+ /world/**" in query
    assert views["Q per proposal − their mean (orange = picked)"]["ViewBlueprint:space_origin"] == [rv.Q_BARS]
    assert views["episodes"]["ViewBlueprint:space_origin"] == [rv.EPISODE]
    # quantities of different scale on separate axes: each Q/refinement plot shows one series
    contents = {name: v["ViewContents"]["ViewContents:query"] for name, v in views.items() if "ViewContents" in v}
    assert contents["Q of the pick"] == [rv.Q_PICKED] and contents["Q spread"] == [rv.Q_SPREAD]
    assert contents["refinement (mm)"] == [rv.REFINEMENT_SHIFT]
    assert views["reward, success"]["ScalarAxis"]["ScalarAxis:range"][0] == pytest.approx([-1.2, 1.2])  # not "0"


def _decision(k: int, rng, selected=None):
    from trainer.policy import Decision

    q = -10.0 + rng.normal(size=k)
    if selected is not None:
        q[selected] = q.min() - 0.5      # a pick the critic ranks last (softmax or uniform selection)
    proposals = rng.uniform(-0.6, 0.6, size=(k, 5, 5))
    pick = int(np.argmax(q)) if selected is None else selected
    refinement = 0.05 * rng.normal(size=(5, 5))
    return Decision(proposals[pick] + refinement, proposals, q, pick, refinement)


@pytest.mark.unit
def test_live_view_logs_k_bars_episodes_and_the_decision(tmp_path):
    from preflow_ros.viz import rerun_view as rv
    from preflow_ros.viz.rerun_viz import open_live_view
    from trainer.envs import make_env

    assert open_live_view("off", tmp_path / "off.rrd", task=TASK) is None and not (tmp_path / "off.rrd").exists()
    obs, _ = make_env(TASK).reset(seed=0)
    view = open_live_view("file", tmp_path / "live.rrd", task=TASK)
    assert view.scene is not None and view.scene.num_cubes == 1
    rng, dt, k = np.random.default_rng(0), 50_000_000, 4
    decisions, late = [], 0
    for episode, first_ns in ((0, 100_000_000), (1, 2_000_000_000)):  # the sim clock continues across episodes
        view.on_event({"event": "start", "episode": episode, "seed": episode, "stamp_ns": first_ns, "dt_ns": dt})
        for _ in range(late):  # episode 0's last rewards, arriving after episode 1's start (as over DDS)
            view.on_reward(-1.0)
        for i in range(3):
            d = _decision(k, rng, selected=1 if (episode, i) == (1, 2) else None)  # one non-argmax pick
            decisions.append(d)
            view.on_decision(first_ns + 5 * i * dt, obs, d, latency_ms=2.0)
            for _ in range(5 if (episode, i) != (0, 2) else 5 - 3):
                view.on_reward(-1.0)
        view.on_event({"event": "end", "episode": episode, "seed": episode, "success": episode == 1,
                       "length": 15, "return": -15.0, "stamp_ns": first_ns + 15 * dt})
        late = 3
    assert view.close() == tmp_path / "live.rrd"
    rows = read_rrd(tmp_path / "live.rrd")

    # K bars, each at its proposal, the pick drawn over its bar in orange, values = Q - mean Q
    for j, d in enumerate(decisions):
        q = d.q_values
        for kk in range(k):
            bar = rows[f"/{rv.Q_BARS}/k{kk:02d}"][j]
            assert _values(bar, "BarChart:abscissa") == [kk - 0.5]     # the bar centred on tick kk
            assert _values(bar, "BarChart:values") == pytest.approx([q[kk] - q.mean()], abs=1e-6)
        picked = rows[f"/{rv.Q_BARS}/picked"][j]
        assert _values(picked, "BarChart:abscissa") == [d.selected - 0.5]
        axis = _values(rows[f"/{rv.Q_BARS}/{rv.Q_AXIS_BARS}"][j], "BarChart:values")   # symmetric, round bound
        assert axis[0] == -axis[1] >= np.abs(q - q.mean()).max() and axis[0] in (0.5, 1.0, 2.0, 5.0)
    orange = int.from_bytes(bytes(rv.SELECTED_RGBA), "big")   # RGBA packed as 0xRRGGBBAA
    assert rows[f"/{rv.Q_BARS}/picked"][0]["BarChart:color"] == [orange]
    # episodes separated: step continues (episode 1 starts after episode 0's last step), lanes say the outcome
    lanes = [(r["step"], r["StateChange:state"][0]) for r in rows[f"/{rv.EPISODE}"]]
    assert lanes[-1][0] == 16 and any(s == 0 and "success" not in t and "failure in 15 steps" in t for s, t in lanes)
    assert any(s == 16 and "episode 1 · seed 1 · success in 15 steps" in t for s, t in lanes)
    decision_steps = [r["step"] for r in rows[f"/{rv.DECISION}"]]
    assert decision_steps == [0, 5, 10, 16, 21, 26]
    texts = [r["TextDocument:text"][0] for r in rows[f"/{rv.DECISION}"]]
    assert "picked **proposal" in texts[0] and "the best" in texts[0] and "of episode 0" in texts[0]
    assert f"ranked {k} by the critic" in texts[-1]          # a pick other than the best is said so
    # the scene: posed (approximately, from the observation), K paths from the gripper, the chunk sent
    assert any(p.startswith(f"/{rv.ROBOT}/") for p in rows) and any(p.startswith(f"/{rv.OBJECTS}/") for p in rows)
    strips = rows[f"/{rv.PROPOSALS}"][0]["LineStrips3D:strips"]
    assert len(strips) == k and all(len(s) == 6 for s in strips)
    assert len(rows[f"/{rv.REFINED}"]) == len(decisions) == len(rows[f"/{rv.SELECTED}"])
    # per-step reward and return (with a gap where episode 1 starts), success at each end
    ret = sorted((r["step"], _values(r, "Scalars:scalars")[0]) for r in rows[f"/{rv.RETURN}"] if "step" in r)
    assert ret[:15] == [(s, -float(s)) for s in range(1, 16)]          # the late rewards still count for episode 0
    assert ret[15][0] == 16 and np.isnan(ret[15][1]) and ret[16:] == [(16 + s, -float(s)) for s in range(1, 16)]
    assert [_values(r, "Scalars:scalars")[0] for r in rows[f"/{rv.SUCCESS}"] if "step" in r] == [0.0, 1.0]
    # one axis per scale: the spread and the refinement are their own series
    assert len([r for r in rows[f"/{rv.Q_SPREAD}"] if "step" in r]) == len(decisions)


@pytest.mark.unit
def test_describe_decision_names_the_pick_and_its_margin():
    from preflow_ros.viz.rerun_viz import describe_decision

    text = describe_decision(np.array([-3.0, -1.0, -2.5]), 1, 12.34, 0.5, "step 7")
    assert "proposal 1** of 3, the best" in text and "ahead of proposal 2 (-2.50) by **1.50**" in text
    assert "12.3 mm" in text and text.startswith("### step 7")
    assert "ranked 3" in describe_decision(np.array([-3.0, -1.0, -2.5]), 0, 0.0, 0.0)
    assert "K = 1" in describe_decision(np.array([-4.0]), 0, 0.0, 0.0)


@pytest.mark.unit
def test_q_colors_run_light_to_deep_with_q():
    from preflow_ros.viz import rerun_view as rv

    c = rv.q_colors(np.array([-2.0, 0.0, -1.0]))
    assert c[1, :3].tolist() == rv.Q_HIGH_RGB.tolist() and c[0, :3].tolist() == rv.Q_LOW_RGB.tolist()
    assert c[0, :3].sum() > c[2, :3].sum() > c[1, :3].sum()      # darker = higher Q
    assert rv.q_colors(np.array([-1.0, -1.0]))[:, :3].tolist() == [rv.Q_HIGH_RGB.tolist()] * 2


@pytest.mark.unit
def test_scene_for_task_is_the_one_recipe():
    from preflow_ros.interface.labels import CUBE_COUNTS, num_cubes
    from preflow_ros.viz.mujoco_scene import scene_for_task
    from trainer.envs import make_env, mujoco_model_data

    env = make_env(TASK)
    ts = scene_for_task(TASK, env)
    assert ts.scene.model is mujoco_model_data(env)[0] and ts.num_cubes == CUBE_COUNTS["cube-single"] == 1
    assert num_cubes("scene-play-singletask-task1-v0") == 0
    assert ts.action_scale.tolist() == pytest.approx([0.05, 0.05, 0.05])
    names = {ts.scene.body_names[b] for b in ts.scene.robot_bodies}
    assert "ur5e/robotiq/left_pad" in names and "object_0" not in names and "world" not in names
    assert ts.qpos_from_obs(env.reset(seed=0)[0]).shape == (env.unwrapped._model.nq,)


@pytest.mark.unit
def test_live_view_keeps_a_late_start_event_in_its_episode(tmp_path):
    """Over DDS an episode's start event can be handled after its first observation (the node counts
    late_episode_start): that decision still opens the new episode, and the late event names it."""
    from preflow_ros.viz import rerun_view as rv
    from preflow_ros.viz.rerun_viz import open_live_view

    view = open_live_view("file", tmp_path / "late.rrd")          # no task: no scene, the rest still logs
    rng, dt = np.random.default_rng(1), 50_000_000
    view.on_event({"event": "start", "episode": 0, "seed": 0, "stamp_ns": 0, "dt_ns": dt})
    view.on_decision(0, np.zeros(28), _decision(3, rng))
    view.on_event({"event": "end", "episode": 0, "seed": 0, "success": False, "length": 5, "return": -5.0,
                   "stamp_ns": 5 * dt})
    view.on_decision(8 * dt, np.zeros(28), _decision(3, rng))   # episode 1's first observation, start not yet in
    view.on_event({"event": "start", "episode": 1, "seed": 1, "stamp_ns": 8 * dt, "dt_ns": dt})
    view.on_decision(13 * dt, np.zeros(28), _decision(3, rng))
    view.close()
    rows = read_rrd(tmp_path / "late.rrd")
    assert [r["step"] for r in rows[f"/{rv.DECISION}"]] == [0, 6, 11]
    assert "step 5 of episode 1" in rows[f"/{rv.DECISION}"][-1]["TextDocument:text"][0]
    lanes = [(r["step"], r["StateChange:state"][0]) for r in rows[f"/{rv.EPISODE}"]]
    assert lanes[-1] == (6, "episode 1 · seed 1 · running") and not rows[f"/{rv.PROPOSALS}"]
