"""Benchmark of the ROS runtime (a measurement, not a test): README "ROS runtime" reports its output.

    python -m preflow_ros.bench.latency --chunks 1000 --episodes 3 --threads 1 --json bench.json
    python -m preflow_ros.bench.latency --checkpoint cube-single-task1 --ks 1,4   # a shipped policy instead

1. Latency: a random-init checkpoint at paper size (4x512 MLPs, 10 critics, 10 flow steps, obs 28,
   chunk 5x5) served by a real policy_node process with K=1 and K=8. A driver node sends
   observations one at a time and waits for each chunk; reported are the node's own
   obs-received -> chunk-published time (its `policy/latency` topic) and the driver's round trip
   (publish -> chunk received, i.e. plus DDS transport), p50/p99 over `--chunks` chunks after
   `--warmup` discarded ones. `--checkpoint` serves that checkpoint (a shipped name or a directory of a
   cube-single policy) instead of the random-init one.
2. Throughput: env steps per second of lockstep episodes through sim_bridge + policy_node, against
   the same episodes in one process (trainer.evaluation.evaluate) and the bare env (zero actions).
"""
from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32
from trajectory_msgs.msg import JointTrajectory

from preflow_ros.graph.private_graph import PrivateGraph
from preflow_ros.interface import conversions, topics
from preflow_ros.interface.conversions import DEFAULT_DT_NS
from preflow_ros.interface.labels import observation_labels
from trainer.agents.preflow import PReFlowAgent
from trainer.checkpoint import save_checkpoint
from trainer.command_runner import standalone
from trainer.config import AgentConfig
from trainer.envs import make_env
from trainer.evaluation import evaluate
from trainer.machine import describe, machine_info
from trainer.policy import Policy

ENV = "cube-single-play-singletask-task1-v0"
DRIVER = "bench_driver"  # the benchmark's own node: it drives the graph and times what comes back


def paper_checkpoint(path: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    cfg = AgentConfig(hidden=(512, 512, 512, 512), num_critics=10, flow_steps=10, horizon=5, num_proposals=8)
    return save_checkpoint(path, PReFlowAgent(28, 5, cfg), env=ENV, step=0)


def observation_pool(n: int = 64, seed: int = 0) -> list[np.ndarray]:
    """Real cube-single observations along random-action trajectories."""
    env, rng = make_env(ENV), np.random.default_rng(seed)
    obs, pool = env.reset(seed=seed)[0], []
    while len(pool) < n:
        pool.append(obs)
        obs, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 5).astype(np.float32))
        if term or trunc:
            obs = env.reset(seed=seed + len(pool))[0]
    return pool


def _percentiles(ms) -> dict:
    ms = np.asarray(ms, dtype=np.float64)
    return {"p50_ms": round(float(np.percentile(ms, 50)), 2), "p99_ms": round(float(np.percentile(ms, 99)), 2),
            "mean_ms": round(float(ms.mean()), 2), "n": int(ms.size)}


def measure_latency(ckpt: Path, k: int, chunks: int, warmup: int, threads: int, workdir: Path) -> dict:
    with PrivateGraph(workdir, node_name=DRIVER) as g:
        d = g.observer
        g.start("policy_node", {"checkpoint": str(ckpt), "num_proposals": k, "torch_threads": threads,
                                "stats_period": 600.0}, threads)
        pub = d.publisher(topics.OBSERVATION, JointState)
        got, node_ms = {}, []
        d.subscribe(topics.ACTION_CHUNK, JointTrajectory,
                    lambda m: got.setdefault(conversions.stamp_to_ns(m.header.stamp), time.perf_counter()), 100)
        d.subscribe(topics.LATENCY, Float32, lambda m: node_ms.append(m.data), 10_000)
        assert d.spin_until(lambda: pub.get_subscription_count() > 0 and d.node.count_publishers(topics.ACTION_CHUNK),
                            120), "policy_node did not come up"
        d.spin_for(1.0)  # let both directions of discovery settle
        pool, labels, rtt = observation_pool(), observation_labels(ENV, 28), []
        for i in range(warmup + chunks):
            stamp = (i + 1) * DEFAULT_DT_NS
            sent = time.perf_counter()
            pub.publish(conversions.observation_msg(pool[i % len(pool)], labels, stamp))
            if not d.spin_until(lambda: stamp in got, 10.0):
                raise RuntimeError(f"no chunk for observation {i} (see {workdir}/policy_node.log)")
            if i >= warmup:
                rtt.append((got[stamp] - sent) * 1e3)
        d.spin_until(lambda: len(node_ms) >= warmup + chunks, 5.0)
    return {"K": k, "node": _percentiles(node_ms[warmup:]), "round_trip": _percentiles(rtt)}


def measure_throughput(ckpt: Path, k: int, episodes: int, threads: int, workdir: Path) -> dict:
    events = []  # (receipt time, event)
    with PrivateGraph(workdir, node_name=DRIVER) as g:
        g.observer.follow_events(lambda e: events.append((time.perf_counter(), e)))
        g.start("policy_node", {"checkpoint": str(ckpt), "num_proposals": k, "torch_threads": threads}, threads)
        g.start("sim_bridge", {"episodes": episodes}, threads)
        assert g.observer.spin_until(g.observer.finished, 600), "episodes did not finish"
    starts = [t for t, e in events if e["event"] == "start"]
    ends = [(t, e) for t, e in events if e["event"] == "end"]
    ros_steps = sum(e["length"] for _, e in ends)
    ros_rate = ros_steps / (ends[-1][0] - starts[0])

    torch.set_num_threads(threads)
    policy = Policy.load(ckpt, num_proposals=k)
    env = make_env(ENV)
    t0 = time.perf_counter()
    result = evaluate(policy, ENV, episodes=episodes, seed=0, progress=False, env=env)
    inproc_rate = result.mean_episode_length * episodes / (time.perf_counter() - t0)
    env.reset(seed=0)
    t0, n = time.perf_counter(), 0
    for _ in range(episodes * 200):
        _, _, term, trunc, _ = env.step(np.zeros(5, dtype=np.float32))
        n += 1
        if term or trunc:
            env.reset(seed=n)
    env_rate = n / (time.perf_counter() - t0)
    return {"K": k, "episodes": episodes, "ros_lockstep_steps_per_s": round(ros_rate, 1),
            "in_process_steps_per_s": round(inproc_rate, 1), "env_only_steps_per_s": round(env_rate, 1),
            "ros_vs_in_process": round(ros_rate / inproc_rate, 3)}


def add_arguments(p) -> None:
    p.add_argument("--chunks", type=int, default=1000)
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--threads", type=int, default=1, help="torch threads in every process")
    p.add_argument("--ks", default="1,8")
    p.add_argument("--checkpoint", default=None, help="a cube-single checkpoint (shipped name or directory) to "
                                                      "serve instead of the random-init paper-size one")


def run(args) -> dict:
    os.environ.setdefault("MUJOCO_GL", "disable")
    work = Path(tempfile.mkdtemp(prefix="preflow_bench_"))
    ckpt = args.checkpoint or paper_checkpoint(work / "paper_ckpt")
    out = {"machine": {**machine_info(args.threads), "cpus": os.cpu_count(), "load_avg_start": os.getloadavg(),
                       "python": platform.python_version()},
           "threads": args.threads, "checkpoint": str(args.checkpoint or "random-init paper size"),
           "latency": [], "throughput": []}
    print(f"Machine: {describe(out['machine'])}", flush=True)
    for k in map(int, args.ks.split(",")):
        out["latency"].append(measure_latency(ckpt, k, args.chunks, args.warmup, args.threads, work))
        print(json.dumps(out["latency"][-1]), flush=True)
        out["throughput"].append(measure_throughput(ckpt, k, args.episodes, args.threads, work))
        print(json.dumps(out["throughput"][-1]), flush=True)
    return finish(out)


def finish(out: dict) -> dict:
    """Stamp the end-of-run load average (shared by the ROS benchmarks); `--json` writes what `run` returns."""
    out["machine"]["load_avg_end"] = os.getloadavg()
    return out


main = standalone("preflow_ros.bench.latency")


if __name__ == "__main__":
    sys.exit(main())
