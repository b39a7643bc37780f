"""The Rerun layout for one question: why did the policy send this chunk?

Entity paths, colours and the blueprint live here; `preflow_ros.viz.rerun_viz` logs to these paths.
The same blueprint travels in every recording (the live node, `preflow demo`, `preflow replay --rrd`).

    world/scene/robot/<body>/...  the arm and gripper's visual geoms (static), posed per body by
    world/scene/objects/<body>/.. forward kinematics; objects: floor, cubes, targets
    world/effector                the gripper's pinch point (the close-up view follows it)
    world/trail                   the path the gripper has taken so far this episode
    world/plan/proposals          the K behavior proposals' gripper paths, coloured by Q (light = low)
    world/plan/selected           the critic's pick (orange), world/plan/refined the chunk sent (green),
    world/plan/executed           where the gripper actually went during that chunk (replay only)
    policy/q_values/kNN, /picked  Q of each proposal minus their mean, one bar each (picked: orange;
                                  /axis: two transparent bars that keep the axis symmetric, labelled)
    policy/decision               the decision in words: pick, margins, refinement size
    episode                       one lane per episode (seed, outcome)
    metrics/...                   return; reward, success; Q of the pick; Q spread; refinement; latency
    events                        the episode events as text

Timelines: `step` (default: env steps; in a node's recording it keeps counting across episodes,
each episode starts where the `episode` lane changes), `sim_time` (the sim clock), `time`
(the recorder's wall clock; lockstep episodes run much faster than real time).
"""
from __future__ import annotations

import numpy as np

# ---- entity paths ----
SCENE, EFFECTOR, TRAIL = "world/scene", "world/effector", "world/trail"
ROBOT, OBJECTS = f"{SCENE}/robot", f"{SCENE}/objects"
PROPOSALS, SELECTED, REFINED, EXECUTED = ("world/plan/proposals", "world/plan/selected", "world/plan/refined",
                                          "world/plan/executed")
WAYPOINTS = "world/plan/waypoints"
Q_BARS, DECISION, EPISODE, EVENTS = "policy/q_values", "policy/decision", "episode", "events"
Q_AXIS_BARS = "axis"   # policy/q_values/axis: two transparent bars that keep the Q axis symmetric
RETURN, REWARD, SUCCESS = "metrics/episode/return", "metrics/step/reward", "metrics/step/success"
Q_PICKED, Q_SPREAD = "metrics/q/picked", "metrics/q/spread"
REFINEMENT_NORM, REFINEMENT_SHIFT = "metrics/refinement/norm", "metrics/refinement/shift_mm"
LATENCY = "metrics/latency/chunk_ms"
DEFAULT_TIMELINE = "step"

# ---- colours (RGBA) and line widths (negative radii are UI points: readable at any zoom) ----
Q_LOW_RGB, Q_HIGH_RGB = np.array([198, 214, 234]), np.array([16, 62, 158])   # light blue .. deep blue
SELECTED_RGBA, REFINED_RGBA = (255, 127, 0, 255), (0, 168, 60, 255)
EXECUTED_RGBA, TRAIL_RGBA, EFFECTOR_RGBA = (200, 30, 160, 255), (120, 120, 120, 160), (200, 30, 160, 255)
VIEW_BACKGROUND = (214, 220, 230, 255)   # the floor is white: a light theme's white background would hide it
PROPOSAL_RADIUS, SELECTED_RADIUS, REFINED_RADIUS, EXECUTED_RADIUS, TRAIL_RADIUS = -1.5, -4.0, -2.5, -2.0, -1.0

# OGBench manipulation tables: the UR5e at the origin, cubes and targets in x 0.25..0.6, |y| < 0.35.
WORKSPACE_EYE, WORKSPACE_TARGET = (1.05, -0.62, 0.62), (0.36, 0.08, 0.16)
CLOSE_UP_OFFSET = (0.06, -0.08, 0.07)   # the close-up eye, from the gripper


def q_colors(q: np.ndarray) -> np.ndarray:
    """(K, 4) uint8: each proposal's colour on the light->deep blue ramp over this decision's Q range."""
    q = np.asarray(q, dtype=np.float64)
    span = q.max() - q.min() if q.size else 0.0
    t = (q - q.min()) / span if span > 0 else np.ones_like(q)
    rgb = Q_LOW_RGB[None] + t[:, None] * (Q_HIGH_RGB - Q_LOW_RGB)[None]
    return np.concatenate([rgb, np.full((len(q), 1), 255)], axis=1).round().astype(np.uint8)


def blueprint():
    """The layout: the scene and the close-up on the left, Q bars, episodes and plots on the right."""
    import rerun.blueprint as rrb

    hidden = rrb.PlotLegend(visible=False)
    workspace = rrb.Spatial3DView(
        name="workspace: arm, cube, target and the plans", origin="world",
        eye_controls=rrb.EyeControls3D(position=WORKSPACE_EYE, look_target=WORKSPACE_TARGET, eye_up=(0, 0, 1)),
        background=VIEW_BACKGROUND, line_grid=rrb.LineGrid3D(visible=False))
    close_up = rrb.Spatial3DView(  # the arm hidden: the paths start inside the gripper's fingers
        name="close-up at the gripper (arm hidden)", origin=EFFECTOR,   # in the gripper's frame: follows it
        contents=["+ /world/**", f"- /{ROBOT}/**", f"- /{TRAIL}"],
        eye_controls=rrb.EyeControls3D(position=CLOSE_UP_OFFSET, look_target=(0, 0, 0), eye_up=(0, 0, 1)),
        background=VIEW_BACKGROUND, line_grid=rrb.LineGrid3D(visible=False))
    plots = rrb.Vertical(
        rrb.BarChartView(name="Q per proposal − their mean (orange = picked)", origin=Q_BARS,
                         plot_legend=rrb.PlotLegend(visible=False)),
        rrb.StateTimelineView(name="episodes", origin=EPISODE),
        rrb.Horizontal(
            rrb.TimeSeriesView(name="return", origin="metrics/episode"),
            rrb.TimeSeriesView(name="reward, success", origin="metrics/step", axis_y=rrb.ScalarAxis(range=(-1.2, 1.2)),
                               plot_legend=rrb.PlotLegend("LeftTop")),
        ),
        rrb.Horizontal(
            rrb.TimeSeriesView(name="Q of the pick", origin="metrics/q", contents=[Q_PICKED], plot_legend=hidden),
            rrb.TimeSeriesView(name="Q spread", origin="metrics/q", contents=[Q_SPREAD],
                               plot_legend=hidden),
            rrb.TimeSeriesView(name="refinement (mm)", origin="metrics/refinement", contents=[REFINEMENT_SHIFT],
                               plot_legend=hidden),
        ),
        rrb.Tabs(
            rrb.TextLogView(name="events", origin=EVENTS),
            rrb.TimeSeriesView(name="latency (ms)", origin="metrics/latency", plot_legend=hidden),
            rrb.TimeSeriesView(name="|δ·y|", origin="metrics/refinement", contents=[REFINEMENT_NORM],
                               plot_legend=hidden),
        ),
        row_shares=[3, 1, 2, 2, 2],
    )
    left = rrb.Vertical(workspace, rrb.Horizontal(close_up, rrb.TextDocumentView(name="why this chunk",
                                                                                  origin=DECISION),
                                                  column_shares=[1, 1]),
                        row_shares=[3, 2])
    return rrb.Blueprint(
        rrb.Horizontal(left, plots, column_shares=[11, 9]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=DEFAULT_TIMELINE, fps=10.0, state="collapsed"),
        auto_views=False,
    )
