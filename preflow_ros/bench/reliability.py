"""Load and contention benchmark of the ROS runtime (a measurement, not a test): docs/reliability.md.

    python -m preflow_ros.bench.reliability --seconds 20 --json docs/bench/reliability.json

1. Threads under contention: the embedded policy at K = 8 served by a real policy_node with
   torch_threads 0 (torch's default: all cores), 1 and 2, observations published open-loop at
   `--rate` Hz, once on the machine as it is and once beside one busy process of the benchmark's own.
   Reported: the share of observations answered, and the round trip (publish -> chunk) p50/p99.
2. Chunk flood: lockstep episodes through sim_bridge + policy_node while a flooder publishes stale
   chunks at `--flood-rate` per second; env steps per second and the bridge's re-sends, without a
   flood, with it under the old re-send rule (always `resend_timeout`, 1 s) and under the current one
   (`flood_resend_timeout`, 0.1 s, once chunks were rejected).
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from preflow_ros.bench.latency import DRIVER, ENV, _percentiles, finish, observation_pool
from preflow_ros.graph.private_graph import PrivateGraph
from preflow_ros.interface import conversions, topics
from preflow_ros.interface.conversions import DEFAULT_DT_NS
from preflow_ros.interface.labels import observation_labels
from trainer.command_runner import standalone
from trainer.machine import describe, machine_info
from trainer.studies.bench import busy_process


def measure_threads(threads: int, contention: bool, seconds: float, rate: float, workdir: Path) -> dict:
    busy = None
    with PrivateGraph(workdir, node_name=DRIVER) as g:
        d = g.observer
        try:
            g.start("policy_node", {"num_proposals": 8, "torch_threads": threads, "stats_period": 600.0}, threads)
            pub = d.publisher(topics.OBSERVATION, JointState)
            got: dict[int, float] = {}
            d.subscribe(topics.ACTION_CHUNK, JointTrajectory,
                        lambda m: got.setdefault(conversions.stamp_to_ns(m.header.stamp), time.perf_counter()), 100)
            assert d.spin_until(lambda: pub.get_subscription_count() > 0
                                and d.node.count_publishers(topics.ACTION_CHUNK), 120), "policy_node did not come up"
            d.spin_for(1.0)
            busy = busy_process() if contention else None
            pool, labels, sent = observation_pool(), observation_labels(ENV, 28), {}
            period, start = 1.0 / rate, time.perf_counter()
            for i in range(int(seconds * rate)):
                stamp = (i + 1) * DEFAULT_DT_NS
                sent[stamp] = time.perf_counter()
                pub.publish(conversions.observation_msg(pool[i % len(pool)], labels, stamp))
                d.spin_until(lambda: time.perf_counter() >= start + (i + 1) * period, period + 1.0)
            d.spin_for(1.0)
        finally:
            if busy is not None:
                busy.kill()
                busy.wait()
    rtt = [(got[s] - t) * 1e3 for s, t in sent.items() if s in got]
    return {"torch_threads": threads, "contention": contention, "rate_hz": rate, "sent": len(sent),
            "answered": len(rtt), "answered_share": round(len(rtt) / len(sent), 4),
            "round_trip": _percentiles(rtt) if rtt else {}}


def measure_flood(flood_rate: float, episodes: int, workdir: Path, flood_resend_timeout: float = 0.1) -> dict:
    events = []  # (receipt time, event)
    with PrivateGraph(workdir, node_name=DRIVER) as g:
        d = g.observer
        d.follow_events(lambda e: events.append((time.perf_counter(), e)))
        diag = d.follow_diagnostics()
        flood_pub = d.publisher(topics.ACTION_CHUNK, JointTrajectory)
        g.start("policy_node", {"torch_threads": 1}, 1)
        g.start("sim_bridge", {"episodes": episodes, "diagnostics_period": 0.5,
                               "flood_resend_timeout": flood_resend_timeout}, 1)
        stale = JointTrajectory(points=[JointTrajectoryPoint(positions=[0.0] * 5) for _ in range(5)])
        stale.header.stamp = conversions.ns_to_stamp(1)
        sent, t_flood = 0, None
        deadline = time.monotonic() + 900
        while not d.finished():
            if time.monotonic() > deadline:
                raise RuntimeError("episodes did not finish")
            if flood_rate and any(e["event"] == "start" for _, e in events):
                t_flood = t_flood or time.monotonic()
                while sent < (time.monotonic() - t_flood) * flood_rate:  # a steady rate, not a burst
                    flood_pub.publish(stale)
                    sent += 1
            d.spin_once(0.001 if flood_rate else 0.05)
        d.spin_for(1.0)
    starts = [t for t, e in events if e["event"] == "start"]
    ends = [(t, e) for t, e in events if e["event"] == "end"]
    steps = sum(e["length"] for _, e in ends)
    bridge = diag.get("sim_bridge", {})
    return {"flood_rate": flood_rate, "flood_resend_timeout": flood_resend_timeout, "episodes": len(ends),
            "steps_per_s": round(steps / (ends[-1][0] - starts[0]), 1),
            "flood_chunks_sent": sent, "resends": int(bridge.get("resends", 0)),
            "rejected_stale": int(bridge.get("rejected_stale", 0))}


def add_arguments(p) -> None:
    p.add_argument("--seconds", type=float, default=20.0, help="observation stream per thread setting")
    p.add_argument("--rate", type=float, default=20.0, help="observations per second")
    p.add_argument("--threads", default="0,1,2")
    p.add_argument("--episodes", type=int, default=3, help="episodes per flood measurement")
    p.add_argument("--flood-rate", type=float, default=1000.0, help="stale chunks per second in the flood")
    p.add_argument("--skip-threads", action="store_true", help="only the flood measurement")


def run(args) -> dict:
    os.environ.setdefault("MUJOCO_GL", "disable")
    work = Path(tempfile.mkdtemp(prefix="preflow_reliability_"))
    out = {"machine": {**machine_info(), "cpus": os.cpu_count(), "load_avg_start": os.getloadavg()}, "threads": [],
           "flood": []}
    print(f"Machine: {describe(out['machine'])}", flush=True)
    for contention in () if args.skip_threads else (False, True):
        for threads in map(int, args.threads.split(",")):
            out["threads"].append(measure_threads(threads, contention, args.seconds, args.rate, work))
            print(json.dumps(out["threads"][-1]), flush=True)
    for rate, resend in ((0.0, 0.1), (args.flood_rate, 1.0), (args.flood_rate, 0.1)):
        out["flood"].append(measure_flood(rate, args.episodes, work, resend))
        print(json.dumps(out["flood"][-1]), flush=True)
    return finish(out)


main = standalone("preflow_ros.bench.reliability")


if __name__ == "__main__":
    sys.exit(main())
