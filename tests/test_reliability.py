"""Faults found under fuzzing and load (no ROS graph here; tests/test_ros_fuzz.py runs the nodes).

Each test below failed on the code before the fix it guards: a bad start event raised out of
`PolicyRuntime.on_event`, near-float32-limit observations produced NaN chunks, a `.partial` killed
before its first message could not be recovered, a restarted bridge made every start look late,
and a missing dataset left an empty run directory behind.
"""
from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch
from std_msgs.msg import String

from preflow_ros.graph.private_graph import ends_of
from preflow_ros.interface import conversions
from preflow_ros.interface.labels import observation_labels
from preflow_ros.policy_runtime import NonFiniteDecision, PolicyRuntime
from trainer.policy import Policy

ENV = "cube-single-play-singletask-task1-v0"
LABELS = observation_labels(ENV, 28)


@pytest.fixture(scope="module")
def runtime():
    return PolicyRuntime(Policy.load(None), warn=lambda _: None)


def event(**fields) -> String:
    return String(data=json.dumps(fields))


def obs_msg(values, stamp_ns):
    return conversions.observation_msg(np.asarray(values, dtype=np.float64), LABELS, stamp_ns)


BAD_START_EVENTS = {  # each of these raised ValueError/OverflowError/RuntimeError out of on_event before
    "stamp is a string": '{"event": "start", "seed": 1, "stamp_ns": "abc"}',
    "stamp is a list": '{"event": "start", "seed": 1, "stamp_ns": [1, 2]}',
    "dt is NaN": '{"event": "start", "seed": 1, "dt_ns": NaN}',
    "dt is Infinity": '{"event": "start", "seed": 1, "dt_ns": Infinity}',
    "dt is 1e30": '{"event": "start", "seed": 1, "dt_ns": 1e30}',
    "seed is 2**70": '{"event": "start", "seed": %d}' % 2 ** 70,
    "seed is negative": '{"event": "start", "seed": -5}',
    "seed is a bool": '{"event": "start", "seed": true}',
    "seed is a float": '{"event": "start", "seed": 1.5}',
    "no seed": '{"event": "start"}',
    "episode is huge": '{"event": "start", "seed": 1, "episode": 1e400}',
    "success is a string": '{"event": "end", "success": "yes"}',
    "return is NaN": '{"event": "end", "return": NaN}',
    "task is a dict": '{"event": "start", "seed": 1, "task": {}}',
    "ends is not a list": '{"event": "finished", "ends": {"event": "end"}}',
    "ends holds a start": '{"event": "finished", "ends": [{"event": "start", "seed": 1}]}',
    "ends holds a bad end": '{"event": "finished", "ends": [{"event": "end", "success": "yes"}]}',
    "ends nests ends": '{"event": "finished", "ends": [{"event": "end", "ends": []}]}',
    "ends is too long": '{"event": "finished", "ends": [%s]}' % ", ".join(['{"event": "end"}'] * 10_001),
}


@pytest.mark.parametrize("name", sorted(BAD_START_EVENTS))
def test_every_bad_event_field_is_rejected_and_the_runtime_keeps_serving(runtime, name):
    with pytest.raises(conversions.MessageRejected) as e:
        runtime.on_event(String(data=BAD_START_EVENTS[name]))
    assert e.value.reason == "bad_event"
    runtime.on_event(event(event="start", seed=3, stamp_ns=0, dt_ns=50_000_000))
    answer = runtime.answer(obs_msg(np.zeros(28), 0))
    assert np.isfinite(cv_chunk(answer)).all()


def cv_chunk(answer) -> np.ndarray:
    return np.array([p.positions for p in answer.chunk.points])


def _random_value(rng: random.Random, depth: int = 0):
    kinds = [lambda: rng.randint(-2 ** 80, 2 ** 80), lambda: rng.choice([0, 1, -1, 2 ** 63, 2 ** 63 - 1]),
             lambda: rng.uniform(-1e30, 1e30), lambda: rng.choice([math.nan, math.inf, -math.inf, 1e308]),
             lambda: rng.choice([True, False, None]), lambda: "".join(rng.choice("ab\x00é") for _ in range(5)),
             lambda: "x" * rng.choice([0, 300])]
    if depth < 2:
        kinds += [lambda: [_random_value(rng, depth + 1) for _ in range(2)],
                  lambda: {"k": _random_value(rng, depth + 1)}]
    return rng.choice(kinds)()


def test_fuzzed_events_never_raise_anything_but_a_rejection(runtime):
    """2,000 events with random values in every field: each is accepted or rejected, nothing else;
    every accepted start leaves the runtime able to build a chunk (dt_ns reaches the chunk message)."""
    rng = random.Random(0)
    fields = ["seed", "stamp_ns", "dt_ns", "episode", "task", "success", "return", "length", "reason"]
    accepted = 0
    for _ in range(2000):
        ev = {"event": rng.choice(["start", "end", "finished", "other"])}
        ev.update({f: _random_value(rng) for f in rng.sample(fields, rng.randint(0, len(fields)))})
        try:
            runtime.on_event(String(data=json.dumps(ev, allow_nan=True)))
        except conversions.MessageRejected:
            continue
        accepted += 1
        runtime.answer(obs_msg(np.zeros(28), rng.randint(0, 2 ** 62)))
    assert accepted > 0
    runtime.on_event(event(event="start", seed=1, stamp_ns=0))
    assert np.isfinite(cv_chunk(runtime.answer(obs_msg(np.zeros(28), 0)))).all()


def test_a_monitor_learns_the_ends_it_missed_from_the_finished_event():
    ends = [{"event": "end", "episode": i, "success": i == 1} for i in range(3)]
    late = [conversions.event_from_msg(conversions.event_msg({"event": "finished", "episodes": 3, "ends": ends}))]
    assert ends_of(late) == ends
    # one end received directly and repeated by the finished event counts once
    assert ends_of([ends[2], *late]) == ends
    assert ends_of([ends[0]]) == [ends[0]]


def test_observations_near_the_float32_limit_are_rejected_not_answered_with_nan(runtime):
    assert not np.isfinite(Policy.load(None).decide(np.full(28, 1e38, np.float32)).chunk).all()  # the fault
    with pytest.raises(conversions.MessageRejected) as e:
        runtime.answer(obs_msg(np.full(28, 1e38), 5))
    assert e.value.reason == "out_of_range"


def test_fuzzed_observations_never_give_a_non_finite_chunk(runtime):
    rng = np.random.default_rng(0)
    answered = 0
    for i in range(3000):
        top = rng.choice([6.5, 38.0])  # half near the accepted limit, half up to the float32 limit
        values = rng.standard_normal(28) * 10.0 ** rng.uniform(-3, top, 28)
        try:
            answer = runtime.answer(obs_msg(values, 10 ** 9 + i))
        except conversions.MessageRejected as e:
            assert e.reason in ("out_of_range", "non_finite_decision", "non_finite")
            continue
        answered += 1
        assert np.isfinite(cv_chunk(answer)).all()
    assert answered > 0


def test_a_non_finite_decision_is_never_published():
    """Corrupt weights (NaN) give NaN decisions for every observation: rejected and counted."""
    policy = Policy.load(None)
    with torch.no_grad():
        next(policy.agent.behavior.parameters()).fill_(float("nan"))
    rt = PolicyRuntime(policy, warn=lambda _: None)
    with pytest.raises(NonFiniteDecision) as e:
        rt.answer(obs_msg(np.zeros(28), 1))
    assert e.value.counter == "non_finite_decisions" and rt.last is None


def test_a_restarted_bridge_is_not_a_late_episode_start(runtime):
    """A new bridge's clock starts at 0 again: its starts are on time, though old stamps were higher."""
    rt = PolicyRuntime(Policy.load(None), warn=lambda _: None)
    rt.on_event(event(event="start", seed=0, episode=0, stamp_ns=0))
    for k in range(1, 5):  # the old bridge ran a while
        rt.answer(obs_msg(np.zeros(28), k * 250_000_000 + 10 ** 10))
    rt.on_event(event(event="start", seed=0, episode=0, stamp_ns=0))   # restarted bridge, episode 0
    rt.answer(obs_msg(np.zeros(28), 0))
    rt.on_event(event(event="end", episode=0, stamp_ns=10 ** 9))
    rt.on_event(event(event="start", seed=1, episode=1, stamp_ns=2 * 10 ** 9))
    assert rt.counts["late_episode_start"] == 0
    # genuinely late: the episode's first observation was answered before its start event
    rt.on_event(event(event="end", episode=1, stamp_ns=3 * 10 ** 9))
    rt.answer(obs_msg(np.zeros(28), 4 * 10 ** 9))
    rt.on_event(event(event="start", seed=2, episode=2, stamp_ns=4 * 10 ** 9))
    assert rt.counts["late_episode_start"] == 1


KILL_AT_START = """
import os, signal, sys
from pathlib import Path
from preflow_ros.bags.writer import EpisodeRecorder
rec = EpisodeRecorder(Path(sys.argv[1]), {"checkpoint": {"sha256": "x"}, "params": {}})
rec.start_episode({"episode": 0, "seed": 7, "env": "cube-single-play-singletask-task1-v0"})
os.kill(os.getpid(), signal.SIGKILL)  # before the first message: no schema, no channel yet
"""


@pytest.mark.slow
def test_a_partial_killed_before_its_first_message_is_recoverable(tmp_path):
    from preflow_ros.bags.reader import read_episode
    from preflow_ros.bags.writer import recover_partial

    r = subprocess.run([sys.executable, "-c", KILL_AT_START, str(tmp_path)], timeout=120)
    assert r.returncode == -signal.SIGKILL
    (partial,) = tmp_path.glob("*.partial")
    ep = read_episode(recover_partial(partial))
    assert not ep.complete and ep.outcome["complete"] is False and ep.outcome["messages_recovered"] == 0
    assert ep.episode["seed"] == 7


def test_partials_cut_at_any_byte_are_recoverable_and_garbage_is_not(tmp_path):
    from preflow_ros.bags.layout import BagError
    from preflow_ros.bags.writer import EpisodeRecorder, recover_partial

    rec = EpisodeRecorder(tmp_path / "src", {"params": {}})
    rec.start_episode({"episode": 0, "seed": 1})
    rec.write("observation", obs_msg(np.zeros(28), 5), 5)
    rec._file.flush()
    whole = next((tmp_path / "src").glob("*.partial")).read_bytes()
    for cut in (0, 3, 8, 40, len(whole) // 2, len(whole)):
        path = tmp_path / f"episode_{cut:04d}.mcap.partial"
        path.write_bytes(whole[:cut])
        assert recover_partial(path).exists()
    garbage = tmp_path / "episode_9999.mcap.partial"
    garbage.write_bytes(os.urandom(64))
    with pytest.raises(BagError, match="not a readable MCAP bag"):
        recover_partial(garbage)


@pytest.mark.slow
def test_training_with_a_missing_dataset_leaves_no_run_directory(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "trainer.cli", "train", "--dataset-path", str(tmp_path / "no.npz"),
                        "--out", str(out), "--steps", "1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert not out.exists()


@pytest.mark.slow
def test_a_dataset_missing_an_array_is_named_not_called_corrupt(tiny_dataset, tmp_path):
    data = dict(np.load(tiny_dataset))
    del data["qvel"]
    bad = tmp_path / "cube-single-play-v0.npz"
    np.savez(bad, **data)
    (tmp_path / "cube-single-play-v0-val.npz").write_bytes(
        tiny_dataset.with_name(tiny_dataset.name.replace(".npz", "-val.npz")).read_bytes())
    r = subprocess.run([sys.executable, "-m", "trainer.cli", "train", "--dataset-path", str(bad),
                        "--out", str(tmp_path / "run"), "--steps", "1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    assert "missing arrays ['qvel']" in r.stderr and "corrupt" not in r.stderr
