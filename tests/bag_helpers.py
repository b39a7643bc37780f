"""Helpers for the bag/replay/Rerun tests.

`record_inprocess` runs the real policy on the real OGBench env in this process and writes the
same messages the policy node and sim bridge put on ROS (the topic table of docs/design.md) through
`EpisodeRecorder`. The committed sample in bags/sample comes from `preflow demo` (bags/README.md
says how; its recorded episodes are what test_replay checks). This helper writes other bags:

    python tests/bag_helpers.py sample /tmp/test-bags --episodes 2
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")

CONTROL_DT = 0.05  # OGBench manipulation control step (s)


# Small builders for the synthetic unit tests; the in-process episodes use the nodes' own code.
def observation_msg(ob: np.ndarray, sim_ns: int):
    from preflow_ros.interface import conversions

    return conversions.observation_msg(ob, [f"obs/{i:02d}" for i in range(len(ob))], sim_ns)


def chunk_msg(chunk: np.ndarray, obs_ns: int):
    from preflow_ros.interface import conversions

    labels = [f"action/{i:02d}" for i in range(chunk.shape[1])]
    return conversions.chunk_msg(chunk, obs_ns, int(CONTROL_DT * 1e9), labels)


def multiarray_msg(values: np.ndarray, labels: list[str]):
    from preflow_ros.interface import conversions

    return conversions.multiarray_msg(np.asarray(values, dtype=np.float32), labels)


def scalar_msg(x: float):
    from std_msgs.msg import Float32

    return Float32(data=float(x))


def record_inprocess(rec, runtime, runner, max_steps: int | None = None) -> Path:
    """One episode through the same code the nodes run (sim_bridge.episode.EpisodeRunner for the env,
    stepping with trainer/rollout.py as the bridge does; preflow_ros.policy_runtime.PolicyRuntime for
    decisions), every message recorded like the node does: log time = this process's clock, header
    stamps = sim time. `max_steps` ends the episode at the first chunk boundary at or past it, as a
    reset (the bridge's reset service), so a chunk is never cut."""
    from preflow_ros.interface import conversions

    start = runner.start()
    event = conversions.event_msg(start)
    runtime.on_event(event)
    rec.start_episode({k: start.get(k) for k in ("episode", "seed", "task", "stamp_ns")})
    rec.write("episode/event", event, time.time_ns())
    rec.write("joint_states", conversions.joint_state_msg(runner.joint_names, *runner.joint_state(), runner.stamp_ns),
              time.time_ns())  # the bridge publishes the initial state too
    while runner.active and (max_steps is None or runner.length < max_steps):
        obs = conversions.observation_msg(runner.obs, runner.labels, runner.stamp_ns)
        rec.write("observation", obs, time.time_ns())
        answer = runtime.answer(obs)
        now = time.time_ns()
        rec.write("action_chunk", answer.chunk, now)
        for topic, msg in answer.trace.items():
            rec.write(topic, msg, now)
        for step in runner.execute(conversions.chunk_from_msg(answer.chunk, runner.action_dim, 64)[1]):
            rec.write("executed_action", conversions.joint_state_msg(runner.action_labels, step.action, [],
                                                            step.start_stamp_ns), time.time_ns())
            rec.write("reward", scalar_msg(step.reward), time.time_ns())
            joints = conversions.joint_state_msg(runner.joint_names, step.qpos, step.qvel, step.stamp_ns)
            rec.write("joint_states", joints, time.time_ns())
    outcome = runner.outcome() if not runner.active else runner.abort()
    end = conversions.event_msg(outcome.as_event(runner.task, runner.stamp_ns))
    rec.write("episode/event", end, time.time_ns())
    return rec.end_episode({"success": outcome.success, "return": outcome.ret, "length": outcome.length,
                            "reason": outcome.reason})


def make_bags(out_dir, episodes: int = 1, seed: int = 0, max_steps: int | None = None,
              checkpoint=None, num_proposals: int | None = None) -> list[Path]:
    import torch

    from preflow_ros.bags.writer import EpisodeRecorder, make_run_meta
    from preflow_ros.policy_runtime import PolicyRuntime
    from sim_bridge.episode import EpisodeRunner
    from trainer.policy import Policy

    torch.set_num_threads(1)  # 2-core machine shared with training: more threads only contend
    policy = Policy.load(checkpoint, num_proposals=num_proposals)
    runner = EpisodeRunner(policy.env, base_seed=seed)
    runtime = PolicyRuntime(policy, seed=seed, warn=lambda _: None)
    params = {"num_proposals": policy.num_proposals, "selection": policy.selection, "seed": seed, "device": "cpu"}
    rec = EpisodeRecorder(out_dir, make_run_meta(checkpoint, params))
    paths = [record_inprocess(rec, runtime, runner, max_steps) for _ in range(episodes)]
    rec.close()
    return paths


def crash_writer(out_dir: str) -> None:
    """For the SIGKILL test: one finished episode, then an open one written until killed."""
    from preflow_ros.bags.writer import EpisodeRecorder

    rec = EpisodeRecorder(out_dir, {"checkpoint": {"sha256": "00"}, "params": {}}, flush_interval_s=0.02)
    rng = np.random.default_rng(0)
    for episode in range(2):
        rec.start_episode({"episode": episode, "seed": episode, "task": "synthetic"})
        for i in range(10**9 if episode else 20):
            ns = 1_000_000_000 + i * 1_000_000
            rec.write("observation", observation_msg(rng.normal(size=7), ns), ns)
            rec.write("action_chunk", chunk_msg(rng.uniform(-1, 1, size=(4, 5)), ns), ns + 1)
            if episode and i == 200:
                print("WRITING", flush=True)  # the parent kills us from here on
            if episode:
                time.sleep(0.001)
        rec.end_episode({"success": True, "return": 0.0, "length": 20})


def listen(topics: list[str], types: list[str], count: int, out: str, timeout_s: float) -> None:
    """A plain rclpy subscriber: raw bytes of every message on `topics`, dumped to JSON."""
    import base64
    import json

    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from preflow_ros.bags.ros2msg import message_class

    rclpy.init()
    node = rclpy.create_node("bag_test_listener")
    got: list[dict] = []
    # VOLATILE matches every offer (a TRANSIENT_LOCAL request would refuse the volatile publishers).
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    for topic, type_name in zip(topics, types):
        node.create_subscription(message_class(type_name), topic,
                                 lambda data, t=topic: got.append({"topic": t, "t": time.monotonic(),
                                                                    "data": base64.b64encode(data).decode()}),
                                 qos, raw=True)
    print("READY", flush=True)
    deadline = time.monotonic() + timeout_s
    while len(got) < count and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    Path(out).write_text(json.dumps(got))
    node.destroy_node()
    rclpy.shutdown()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="bag test helpers; `sample` writes bags from the embedded policy")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("sample", help="episode bags from the embedded policy, run in process")
    s.add_argument("out")
    s.add_argument("--episodes", type=int, default=1)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--max-steps", type=int, default=None)
    c = sub.add_parser("crash-writer")
    c.add_argument("out")
    li = sub.add_parser("listen")
    li.add_argument("--topics", nargs="+", required=True)
    li.add_argument("--types", nargs="+", required=True)
    li.add_argument("--count", type=int, required=True)
    li.add_argument("--out", required=True)
    li.add_argument("--timeout", type=float, default=60.0)
    a = p.parse_args(argv)
    if a.cmd == "sample":
        for path in make_bags(a.out, a.episodes, a.seed, a.max_steps):
            print(path, path.stat().st_size, "bytes")
    elif a.cmd == "crash-writer":
        crash_writer(a.out)
    else:
        listen(a.topics, a.types, a.count, a.out, a.timeout)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
