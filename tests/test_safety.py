"""Motion limits, the watchdog rule, the health rules and the marker geometry, without ROS graphs."""
from __future__ import annotations

import math

import numpy as np
import pytest

from preflow_ros.node_health import ERROR, OK, WARN, HealthReport, NodeState
from preflow_ros.safety import LimitsError, MotionLimits, Watchdog, watchdog_timeout_ns


def test_limits_bound_each_dimension_then_the_change_between_consecutive_actions():
    limits = MotionLimits.build(2, -1.0, 1.0, lower=[-0.5], upper=[0.5, 1.0], max_change=[0.2, 0.3])
    chunk = np.array([[0.9, 0.9], [-0.9, 0.9], [0.0, -0.9]], dtype=np.float32)
    sent, counts = limits.apply(chunk, previous=np.array([0.4, 0.0]))
    assert np.all(sent >= limits.lower) and np.all(sent <= limits.upper)
    steps = np.diff(np.vstack([[0.4, 0.0], sent]), axis=0)
    assert np.all(np.abs(steps) <= limits.max_change + 1e-6), steps
    np.testing.assert_allclose(sent, [[0.5, 0.3], [0.3, 0.6], [0.1, 0.3]], atol=1e-6)
    assert counts.bound == 3 and counts.rate == 5 and counts.clipped


def test_a_committed_prefix_is_kept_and_the_rate_bound_starts_from_its_last_point():
    """The running chunk ran out one tick into the prefix: the hold's zero runs there, not the action before."""
    limits = MotionLimits.build(1, -1.0, 1.0, max_change=[0.2])
    committed = np.array([[0.8], [0.0]], dtype=np.float32)      # the last sent chunk's last point, then the hold
    chunk = np.array([[0.8], [0.0], [0.5], [0.5]], dtype=np.float32)   # rtc: the chunk starts with the prefix
    sent, counts = limits.apply(chunk, previous=np.array([0.8]), committed=committed)
    assert np.array_equal(sent[:2], committed)                # what runs is what the chunk says
    np.testing.assert_allclose(sent[2:, 0], [0.2, 0.4], atol=1e-6)   # from the hold's 0, not from 0.8
    assert counts.rate == 2
    # without the prefix the bound chains from the action before, and rewrites the committed points
    plain, _ = limits.apply(chunk, previous=np.array([0.8]))
    assert not np.array_equal(plain[:2], committed)


def test_default_limits_leave_a_chunk_inside_the_env_bounds_bit_for_bit():
    limits = MotionLimits.build(5, -1.0, 1.0)
    chunk = np.random.default_rng(0).uniform(-1, 1, (5, 5)).astype(np.float32)
    sent, counts = limits.apply(chunk, previous=np.zeros(5))
    assert sent.dtype == np.float32 and np.array_equal(sent, chunk) and not counts.clipped
    assert limits.describe()["max_action_change"] == [None] * 5


@pytest.mark.parametrize("kwargs,match", [
    ({"lower": [math.nan]}, "NaN"),
    ({"lower": [0.5], "upper": [0.1]}, "action_lower > action_upper"),
    ({"max_change": [-0.1]}, "must be >= 0"),
    ({"upper": [1.0, 1.0]}, "give 1 or one per action dimension"),
])
def test_limits_that_cannot_be_applied_are_refused_with_the_reason(kwargs, match):
    with pytest.raises(LimitsError, match=match):
        MotionLimits.build(5, -1.0, 1.0, **kwargs)


def test_watchdog_trips_once_per_silence_and_only_when_armed():
    dog = Watchdog(timeout_ns=100)
    assert dog.check(10_000) is None  # never armed: no observation yet
    dog.fresh(0)
    assert dog.check(99) is None
    assert dog.check(130) == 130
    assert dog.check(500) is None     # tripped once; waits for the next fresh observation
    dog.fresh(600)
    dog.disarm()                      # an episode end
    assert dog.check(10_000) is None


def test_the_watchdog_timeout_is_off_at_zero_as_every_duration_and_derived_when_negative():
    dt = 50_000_000
    assert watchdog_timeout_ns(0.0, 5, dt) == 0 and not Watchdog(0).check(10**12)  # off, like max_observation_age 0
    assert watchdog_timeout_ns(-1.0, 5, dt) == 2 * 5 * dt  # two chunk lengths: 0.5 s at 20 Hz
    assert watchdog_timeout_ns(0.3, 5, dt) == 300_000_000


def test_every_duration_parameter_is_off_at_zero_and_derived_when_negative():
    """One rule for the node's durations: 0 is off (or none), a negative value (where allowed) is derived; the
    periods, which cannot be 0, say so by their bound."""
    from preflow_ros.policy_params import PARAMS

    durations = [p for p in PARAMS if p.name.endswith(("_timeout", "_age", "_ms", "_wait", "_period", "_delay"))]
    assert {p.name for p in durations} == {"observation_timeout", "max_observation_age", "min_decision_ms",
                                           "observation_wait", "record_flush_period", "stats_period",
                                           "diagnostics_period", "inference_delay"}
    for spec in durations:
        if spec.min is not None and spec.min > 0:
            continue
        assert "0 = off" in spec.description or "0 = none" in spec.description, spec.name
        assert (spec.min or 0) >= 0 or "negative =" in spec.description or "-1 =" in spec.description, spec.name


def _state(**kw):
    base = dict(lifecycle="active", enabled=True, counts={}, latency={"count": 0}, control_period_ms=50.0)
    return NodeState(**{**base, **kw})


def test_health_rules_judge_the_last_period_per_concern():
    report = HealthReport()
    levels = lambda s: {st.name.split(": ")[1]: st.level for st in report.statuses(s)}  # noqa: E731
    assert levels(_state()) == {"decisions": OK, "input": OK, "limits": OK, "recording": OK}
    got = levels(_state(counts={"rejected_nan": 1, "limited_chunks": 2, "recording_errors": 1}))
    assert got == {"decisions": OK, "input": WARN, "limits": WARN, "recording": ERROR}
    # nothing moved since: back to OK, the totals still shown
    again = report.statuses(_state(counts={"rejected_nan": 1, "limited_chunks": 2, "recording_errors": 1}))
    assert [s.level for s in again] == [OK] * 4 and again[1].values["rejected_nan"] == 1
    slow = _state(latency={"count": 10, "p50_ms": 20.0, "p99_ms": 80.0, "max_ms": 90.0})
    assert levels(slow)["decisions"] == WARN
    assert levels(_state(watchdog_tripped=True))["input"] == ERROR
    assert levels(_state(lifecycle="inactive"))["decisions"] == WARN
    assert levels(_state(lifecycle="unconfigured", configure_error="bad checkpoint"))["decisions"] == ERROR
    assert levels(_state(enabled=False))["decisions"] == WARN


def test_markers_and_the_rerun_view_share_one_geometry():
    from builtin_interfaces.msg import Time
    from visualization_msgs.msg import Marker

    from preflow_ros.interface.labels import observation_labels
    from preflow_ros.viz.decision_paths import decision_paths, effector_from_observation, planned_path
    from preflow_ros.viz.markers import paths_from_markers, proposal_markers

    rng = np.random.default_rng(0)
    proposals, q = rng.uniform(-1, 1, (4, 5, 5)), np.array([0.1, 0.5, -0.2, 0.3])
    start = np.array([0.4, 0.0, 0.2])
    paths = decision_paths(start, proposals, q, 1, proposals[1] * 0.5, np.full(3, 0.05))
    msg = proposal_markers(paths, "world", Time(sec=3))
    assert msg.markers[0].action == Marker.DELETEALL
    got = paths_from_markers(msg)
    assert sorted(got["proposals"]) == [0, 1, 2, 3]
    for k in range(4):
        np.testing.assert_allclose(got["proposals"][k], planned_path(start, proposals[k], np.full(3, 0.05)))
    np.testing.assert_allclose(got["selected"][0], got["proposals"][1])
    np.testing.assert_allclose(got["sent"][0], planned_path(start, proposals[1] * 0.5, np.full(3, 0.05)))
    assert all(m.header.frame_id == "world" for m in msg.markers)
    colours = {m.id: (m.color.r, m.color.g, m.color.b) for m in msg.markers if m.ns == "proposals"}
    assert colours[1] != colours[2]  # by Q: the best deep blue, the worst light
    # the effector from a cube observation (OGBench: (p - centre) * 10)
    obs = np.zeros(28)
    obs[12:15] = [-0.25, 0.5, 2.0]
    labels = observation_labels("cube-single-play-singletask-task1-v0", 28)
    np.testing.assert_allclose(effector_from_observation(labels, obs),
                               [0.4, 0.05, 0.2])


def test_lifecycle_client_transition_ids_are_lifecycle_msgs():
    from lifecycle_msgs.msg import Transition as T

    from preflow_ros.lifecycle_client import transition_id

    assert [transition_id(n, "inactive") for n in ("configure", "cleanup", "activate", "deactivate")] == \
        [T.TRANSITION_CONFIGURE, T.TRANSITION_CLEANUP, T.TRANSITION_ACTIVATE, T.TRANSITION_DEACTIVATE]
    assert [transition_id("shutdown", s) for s in ("unconfigured", "inactive", "active")] == \
        [T.TRANSITION_UNCONFIGURED_SHUTDOWN, T.TRANSITION_INACTIVE_SHUTDOWN, T.TRANSITION_ACTIVE_SHUTDOWN]
