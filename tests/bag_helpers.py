"""Helpers for the bag/replay/Rerun tests, and the generator of the committed sample bag.

`record_inprocess` runs the real policy on the real OGBench env in this process and writes the
same messages the policy node and sim bridge put on ROS (DESIGN.md's topic table) through
`EpisodeRecorder`. Regenerate the sample with:

    python tests/bag_helpers.py bags/sample --episodes 2
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")

ACTION_NAMES = ["effector_dx", "effector_dy", "effector_dz", "effector_dyaw", "gripper"]
CONTROL_DT = 0.05  # OGBench manipulation control step (s)


def stamp(msg_stamp, ns: int) -> None:
    msg_stamp.sec, msg_stamp.nanosec = divmod(int(ns), 1_000_000_000)


def observation_msg(ob: np.ndarray, sim_ns: int):
    from sensor_msgs.msg import JointState

    m = JointState(name=[f"ob/{i}" for i in range(len(ob))], position=[float(x) for x in ob])
    stamp(m.header.stamp, sim_ns)
    return m


def joint_state_msg(env, sim_ns: int):
    import mujoco
    from sensor_msgs.msg import JointState

    model, data = env.unwrapped.model, env.unwrapped.data
    hinges = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    m = JointState(name=[model.joint(j).name for j in hinges],
                   position=[float(data.qpos[model.jnt_qposadr[j]]) for j in hinges],
                   velocity=[float(data.qvel[model.jnt_dofadr[j]]) for j in hinges])
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(sim_ns), 1_000_000_000)
    return m


def chunk_msg(chunk: np.ndarray, obs_ns: int):
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    m = JointTrajectory(joint_names=list(ACTION_NAMES))
    stamp(m.header.stamp, obs_ns)
    for k, a in enumerate(chunk):
        sec, nsec = divmod(int(round(k * CONTROL_DT * 1e9)), 1_000_000_000)
        m.points.append(JointTrajectoryPoint(positions=[float(x) for x in a],
                                             time_from_start=Duration(sec=sec, nanosec=nsec)))
    return m


def multiarray_msg(values: np.ndarray, labels: list[str]):
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension

    values = np.asarray(values, dtype=np.float32)
    m = Float32MultiArray(data=values.ravel().tolist())
    strides = [int(np.prod(values.shape[i:])) for i in range(values.ndim)]
    m.layout.dim = [MultiArrayDimension(label=lab, size=int(n), stride=s)
                    for lab, n, s in zip(labels, values.shape, strides)]
    return m


def scalar_msg(x: float):
    from std_msgs.msg import Float32

    return Float32(data=float(x))


def event_msg(payload: dict):
    from std_msgs.msg import String

    return String(data=json.dumps(payload))


def _decide_and_record(rec, policy, ob, obs_ns: int) -> np.ndarray:
    t0 = time.perf_counter()
    d = policy.decide(ob)
    latency_ms = (time.perf_counter() - t0) * 1e3
    now = time.time_ns()
    rec.write("action_chunk", chunk_msg(d.chunk, obs_ns), now)
    rec.write("policy/proposals", multiarray_msg(d.proposals, ["proposal", "step", "action"]), now)
    rec.write("policy/q_values", multiarray_msg(d.q_values, ["proposal"]), now)
    rec.write("policy/refinement", multiarray_msg(d.refinement, ["step", "action"]), now)
    rec.write("policy/latency", scalar_msg(latency_ms), now)
    return d.chunk


def record_inprocess(rec, policy, env, env_name: str, seed: int, index: int, max_steps: int | None = None) -> Path:
    """One episode: observation -> decide -> execute the chunk's h actions, every message recorded."""
    limit = max_steps or env.spec.max_episode_steps
    policy.reset(seed)
    ob, _ = env.reset(seed=seed)
    rec.start_episode({"episode": index, "seed": seed, "policy_seed": seed, "env": env_name})
    rec.write("episode/event", event_msg({"event": "start", "episode": index, "seed": seed, "task": env_name}),
              time.time_ns())
    step, ret, success, done = 0, 0.0, False, False
    while not done:
        sim_ns = int(round(step * CONTROL_DT * 1e9))
        rec.write("observation", observation_msg(ob, sim_ns), time.time_ns())
        rec.write("joint_states", joint_state_msg(env, sim_ns), time.time_ns())
        for a in _decide_and_record(rec, policy, ob, sim_ns):
            ob, r, term, trunc, info = env.step(a)
            step, ret, success = step + 1, ret + float(r), bool(info.get("success", False))
            rec.write("reward", scalar_msg(r), time.time_ns())
            if term or trunc or step >= limit:
                done = True
                break
    outcome = {"success": success, "return": ret, "length": step}
    rec.write("episode/event", event_msg({"event": "end", "episode": index, **outcome}), time.time_ns())
    return rec.end_episode(outcome)


def make_bags(out_dir, episodes: int = 1, seed: int = 0, max_steps: int | None = None,
              checkpoint=None, num_proposals: int | None = None) -> list[Path]:
    from preflow_ros.bag_writer import EpisodeRecorder, make_run_meta
    from trainer.envs import make_env
    from trainer.policy import Policy

    policy = Policy.load(checkpoint, num_proposals=num_proposals)
    env = make_env(policy.env)
    params = {"num_proposals": policy.num_proposals, "selection": policy.selection, "seed": seed, "device": "cpu"}
    rec = EpisodeRecorder(out_dir, make_run_meta(checkpoint, params))
    paths = [record_inprocess(rec, policy, env, policy.env, seed + i, i, max_steps) for i in range(episodes)]
    rec.close()
    return paths


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="write episode bags from the embedded policy, in process")
    p.add_argument("out")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=None)
    a = p.parse_args(argv)
    for path in make_bags(a.out, a.episodes, a.seed, a.max_steps):
        print(path, path.stat().st_size, "bytes")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
