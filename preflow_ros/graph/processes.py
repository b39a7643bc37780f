"""Run the ROS nodes as child processes on a private, localhost-only ROS graph.

The parts `preflow_ros/graph/private_graph.py` is built from (the demo, the benchmarks and the ROS tests
use that); `tests/test_replay.py` uses the lease and the environment directly. Each run gets its
own ROS_DOMAIN_ID, leased with a file lock so concurrent runs on one machine never share a graph,
and the Fast DDS profile `fastdds_localhost.xml`, which binds discovery and data to 127.0.0.1 and
shared memory (`ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST` alone still opens sockets on every interface).
"""
from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

LOCALHOST_PROFILE = Path(__file__).with_name("fastdds_localhost.xml")
MODULES = {"policy_node": "preflow_ros.policy_node", "sim_bridge": "sim_bridge.node"}
DOMAIN_IDS = range(120, 200)  # 0-101 are the usual ones; stay clear of a user's own graph


class DomainLease:
    """An exclusively held ROS_DOMAIN_ID (released on close or when the process exits)."""

    def __init__(self, ids=DOMAIN_IDS):
        for domain in ids:
            f = open(Path(tempfile.gettempdir()) / f"preflow_ros_domain_{domain}.lock", "w")
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                f.close()
                continue
            self.domain_id, self._file = domain, f
            return
        raise RuntimeError(f"no free ROS domain id in {ids}")

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "DomainLease":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def localhost_env(domain_id: int, base: dict | None = None, **extra: str) -> dict:
    env = dict(os.environ if base is None else base)
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy, and it overrides the discovery range
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               FASTRTPS_DEFAULT_PROFILES_FILE=str(LOCALHOST_PROFILE), RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
               PYTHONUNBUFFERED="1", MUJOCO_GL=env.get("MUJOCO_GL", "disable"), **extra)
    return env


def write_params(path: Path, params: dict) -> Path:
    """A ROS params file (`/**: ros__parameters:`); YAML quoting keeps 'off' a string, not a bool."""
    import yaml

    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}, sort_keys=True))
    return path


def start_node(name: str, params: dict, env: dict, workdir: Path, log: Path, executable: Path | None = None,
               ros_args: tuple = ()) -> subprocess.Popen:
    """`python -m <node module>` (or an installed `executable`, as `ros2 run` runs it)
    `--ros-args [ros_args] --params-file ...`, stdout+stderr to `log`."""
    param_file = write_params(Path(workdir) / f"{name}.params.yaml", params)
    cmd = [str(executable)] if executable else [sys.executable, "-m", MODULES[name]]
    with open(log, "w") as out:  # the child has its own copy of the descriptor
        return subprocess.Popen([*cmd, "--ros-args", *ros_args, "--params-file", str(param_file)], env=env,
                                stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)  # its own process group: Ctrl-C in a terminal reaches us only


def stop_node(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGINT (rclpy shuts down cleanly, bags are finalised), then SIGKILL if it hangs."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode
