"""How fast the policy node stops when its input freezes (a measurement, not a test): docs/ros.md#watchdog.

    python -m preflow_ros.bench.watchdog --trials 50 --timeout 0.5 --json docs/bench/watchdog.json

A driver node plays the robot: it starts an episode, sends a few observations in lockstep (each one
after the chunk answering the previous one), then goes silent. Per trial it records the time from its
last observation to the hold chunk (zero action) the node sends, and the hold's excess over the timeout;
the issue's bound is the timeout plus one control period (50 ms at 20 Hz).
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from preflow_ros.bench.latency import DRIVER, ENV, _percentiles, finish, observation_pool
from preflow_ros.graph.private_graph import PrivateGraph
from preflow_ros.interface import conversions, topics
from preflow_ros.interface.conversions import DEFAULT_DT_NS
from preflow_ros.interface.labels import observation_labels
from trainer.command_runner import standalone
from trainer.machine import describe, machine_info


def episode_start(episode: int, seed: int, stamp_ns: int):
    return String(data=json.dumps({"event": "start", "episode": episode, "seed": seed, "task": ENV,
                                   "stamp_ns": stamp_ns, "dt_ns": DEFAULT_DT_NS}))


def stall_trials(observer, trials: int, observations: int = 3, horizon: int = 5, timeout_s: float = 0.5,
                 labels: list[str] | None = None) -> list[dict]:
    """Per trial: an episode start, `observations` answered in lockstep, then silence until the hold."""

    chunks: list = []
    observer.subscribe(topics.ACTION_CHUNK, JointTrajectory, lambda m: chunks.append((time.perf_counter_ns(), m)))
    observer.wait_for_subscriber(topics.OBSERVATION, JointState)
    observer.wait_for_subscriber(topics.EPISODE_EVENT, String)  # a start the node misses would leave it unarmed
    pool, results, stamp = observation_pool(observations * trials), [], 0
    for trial in range(trials):
        observer.publish(topics.EPISODE_EVENT, episode_start(trial, trial, stamp))
        observer.spin_for(0.05)
        sent_ns = None
        for i in range(observations):
            msg = JointState(name=labels or [], position=pool[trial * observations + i].tolist())
            msg.header.stamp = conversions.ns_to_stamp(stamp)
            seen = len(chunks)
            sent_ns = time.perf_counter_ns()
            observer.publish(topics.OBSERVATION, msg)
            assert observer.spin_until(lambda: len(chunks) > seen, 30), f"trial {trial}: no chunk for {i}"
            stamp += horizon * DEFAULT_DT_NS
        seen = len(chunks)
        got = observer.spin_until(lambda: len(chunks) > seen, timeout_s + 5.0)
        hold_ns, hold = chunks[-1] if got else (None, None)
        zero = hold is not None and not np.any([p.positions for p in hold.points])
        wait_ms = (hold_ns - sent_ns) / 1e6 if got else None
        results.append({"trial": trial, "hold": bool(got and zero), "last_observation_to_hold_ms": wait_ms,
                        "beyond_timeout_ms": None if wait_ms is None else wait_ms - timeout_s * 1e3})
        stamp += horizon * DEFAULT_DT_NS
    return results


def summary(results: list[dict], timeout_s: float) -> dict:
    waits = [r["last_observation_to_hold_ms"] for r in results if r["hold"]]
    beyond = [r["beyond_timeout_ms"] for r in results if r["hold"]]
    return {"trials": len(results), "holds": len(waits), "timeout_ms": timeout_s * 1e3,
            "last_observation_to_hold": _percentiles(waits) if waits else None,
            "beyond_timeout": {**_percentiles(beyond), "max_ms": round(max(beyond), 2)} if beyond else None,
            "within_timeout_plus_one_period": sum(b <= DEFAULT_DT_NS / 1e6 for b in beyond)}


def measure(trials: int, timeout_s: float, workdir: Path, checkpoint: str = "") -> dict:
    with PrivateGraph(workdir, node_name=DRIVER) as g:
        g.start("policy_node", {"checkpoint": checkpoint, "observation_timeout": timeout_s, "torch_threads": 1,
                                "diagnostics_period": 1.0}, torch_threads=1)
        results = stall_trials(g.observer, trials, timeout_s=timeout_s, labels=observation_labels(ENV, 28))
        alive = g.alive("policy_node")
    return {"results": results, "summary": summary(results, timeout_s), "node_alive": alive}


def add_arguments(p) -> None:
    p.add_argument("--trials", type=int, default=50)
    p.add_argument("--timeout", type=float, default=0.5, help="the node's observation_timeout (s)")
    p.add_argument("--checkpoint", default="", help="policy to serve ('' = the embedded default)")


def run(args) -> dict:
    os.environ.setdefault("MUJOCO_GL", "disable")
    machine = {**machine_info(), "cpus": os.cpu_count(), "load_avg_start": os.getloadavg()}
    print(f"Machine: {describe(machine)}", flush=True)
    out = {"machine": machine, **measure(args.trials, args.timeout, Path(tempfile.mkdtemp(prefix="preflow_watchdog_")),
                                     args.checkpoint)}
    print(json.dumps(out["summary"], indent=2), flush=True)
    return finish(out)


main = standalone("preflow_ros.bench.watchdog")


if __name__ == "__main__":
    sys.exit(main())
