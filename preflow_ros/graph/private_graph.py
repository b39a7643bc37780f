"""One private ROS graph: a leased domain id, the nodes as processes, and an in-process observer.

    with PrivateGraph(workdir, node_name="bench_driver") as g:
        events = g.observer.follow_events()
        g.start("policy_node", {"checkpoint": str(ckpt)}, torch_threads=1)
        g.start("sim_bridge", {"episodes": 2})
        assert g.observer.spin_until(g.observer.finished, timeout=120)

Used by `preflow demo` (`preflow_ros/graph/demo.py`), the benchmarks (`preflow_ros/bench/latency.py`,
`preflow_ros/bench/reliability.py`) and the ROS tests (`tests/ros_helpers.py`). The domain lease,
the children's localhost-only environment and starting/stopping a node are in
`preflow_ros/graph/processes.py`; this class puts them together with the observer node and closes
everything in the one order that is safe (see `close`).
"""
from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

from preflow_ros.graph.processes import DomainLease, localhost_env, start_node, stop_node
from preflow_ros.interface import conversions, topics
from preflow_ros.interface.spin import DISCOVERY_SETTLE_S

# What this process's own participant reads from the environment when rclpy creates it.
OWN_ENV_KEYS = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION",
                "ROS_LOCALHOST_ONLY")


def ends_of(events: list[dict]) -> list[dict]:
    """Every end event among `events`, in episode order: those received, and those a finished event repeats
    that were not (a monitor that matched the bridge late misses early ends: the topic keeps only the latest)."""
    received = [e for e in events if e["event"] == "end"]
    have = {e.get("episode") for e in received}
    repeated = [end for f in events if f["event"] == "finished" for end in f.get("ends", [])
                if end.get("episode") not in have]
    return sorted(received + repeated, key=lambda e: e.get("episode", -1))


class Observer:
    """The graph's own rclpy node: subscriptions, publishers and service calls on request.

    Spun by its own executor from the caller's thread only (`spin_*`), so callbacks never run
    while the caller reads what they collected."""

    def __init__(self, context, name: str, spin_period: float = 0.01):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.node = rclpy.create_node(name, context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.qos, self.spin_period = topics.qos_profiles(), spin_period
        self.events: list[dict] = []
        self.diagnostics: dict[str, dict] = {}  # status name -> its latest {key: value}
        self.diagnostics_stamp_ns: dict[str, int] = {}  # status name -> its latest header stamp
        self.diagnostics_level: dict[str, tuple[int, str]] = {}  # status name -> (level, message), latest
        self._publishers: dict = {}
        self._clients: dict = {}

    # ---- subscriptions ----
    def subscribe(self, topic: str, msg_type, callback, qos=None):
        """`qos`: a QoSProfile or a depth; default the interface's profile (`preflow_ros/interface/topics.py`)."""
        return self.node.create_subscription(msg_type, topic, callback, self.qos.get(topic, 10) if qos is None else qos)

    def collect(self, topic: str, msg_type, depth: int = 1000) -> list:
        """Every message on `topic` from now on, in a list that fills while the observer spins."""
        got: list = []
        self.subscribe(topic, msg_type, got.append, depth)
        return got

    def follow_events(self, on_event=None) -> list[dict]:
        """Valid episode events into `events` (and to `on_event`); bad ones are dropped, as some
        tests publish them on purpose. TRANSIENT_LOCAL: the latest event reaches a late joiner."""
        from std_msgs.msg import String

        def received(msg) -> None:
            try:
                event = conversions.event_from_msg(msg)
            except conversions.MessageRejected:
                return
            self.events.append(event)
            if on_event is not None:
                on_event(event)

        self.subscribe(topics.EPISODE_EVENT, String, received)
        return self.events

    def follow_diagnostics(self) -> dict[str, dict]:
        """The nodes' latest diagnostics by status name (`policy_node`, `sim_bridge`)."""
        from diagnostic_msgs.msg import DiagnosticArray

        def received(msg) -> None:
            values = conversions.diagnostics_values(msg)
            self.diagnostics.update(values)
            self.diagnostics_level.update({st.name: (st.level[0], st.message) for st in msg.status})
            self.diagnostics_stamp_ns.update(dict.fromkeys(values, conversions.stamp_to_ns(msg.header.stamp)))

        self.subscribe(topics.DIAGNOSTICS, DiagnosticArray, received)
        return self.diagnostics

    def finished(self) -> bool:
        return any(e["event"] == "finished" for e in self.events)

    def ends(self) -> list[dict]:
        return ends_of(self.events)

    # ---- publishing and services ----
    def publisher(self, topic: str, msg_type):
        """One publisher per topic, with the interface's publisher QoS (`episode/event:publisher`)."""
        if topic not in self._publishers:
            qos = self.qos.get(f"{topic}:publisher", self.qos.get(topic, 10))
            self._publishers[topic] = self.node.create_publisher(msg_type, topic, qos)
        return self._publishers[topic]

    def publish(self, topic: str, msg) -> None:
        self.publisher(topic, type(msg)).publish(msg)

    def wait_for_subscriber(self, topic: str, msg_type, timeout: float = 30.0) -> bool:
        """Until another node subscribes to `topic`. The publisher's own match count would not do: DDS
        counts this observer's subscription too (`follow_events` subscribes to the event topic it publishes
        on), so it could return before the node under test can receive anything."""
        self.publisher(topic, msg_type)
        name, me = self.node.resolve_topic_name(topic), self.node.get_name()

        def another_subscribes() -> bool:
            return any(info.node_name != me for info in self.node.get_subscriptions_info_by_topic(name))

        if not self.spin_until(another_subscribes, timeout):
            return False
        self.spin_for(DISCOVERY_SETTLE_S)  # until that reader has discovered this writer too
        return True

    def call(self, srv_type, name: str, request=None, timeout: float = 30.0):
        """Call service `name` and return its response (AssertionError when it does not answer)."""
        new = name not in self._clients
        client = self._clients.get(name) or self._clients.setdefault(name, self.node.create_client(srv_type, name))
        assert client.wait_for_service(timeout_sec=timeout), f"{name} not available"
        if new:  # the server must discover this client's reply reader too, or the first reply is lost
            self.spin_for(DISCOVERY_SETTLE_S)
        future = client.call_async(srv_type.Request() if request is None else request)
        assert self.spin_until(future.done, timeout), f"{name} did not answer"
        return future.result()

    def call_reset(self, timeout: float = 30.0):
        """Call the bridge's ~/reset (std_srvs/Trigger); returns the response."""
        from std_srvs.srv import Trigger

        return self.call(Trigger, "/sim_bridge/reset", timeout=timeout)

    # ---- spinning ----
    def spin_once(self, timeout: float) -> None:
        """Serve at most one callback, waiting up to `timeout` seconds for it."""
        self.executor.spin_once(timeout_sec=timeout)

    def spin_until(self, predicate, timeout: float) -> bool:
        from preflow_ros.interface.spin import spin_until

        return spin_until(self.executor, predicate, timeout, period=self.spin_period)

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def wait_for_diagnostics(self, *names: str, timeout: float = 30.0) -> bool:
        """Spin until each named node has published diagnostics stamped after this call, so counters
        that are final by now (an episode has ended, injected input was answered) are what
        `diagnostics` holds. The nodes stamp with the system clock, as `time.time_ns` reads it."""
        since = time.time_ns()
        return self.spin_until(lambda: all(self.diagnostics_stamp_ns.get(n, 0) > since for n in names), timeout)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


class PrivateGraph:
    """A leased ROS_DOMAIN_ID on localhost only, node processes on it, and an `Observer` node.

    Logs and params files of the nodes go to `workdir/<name>.log` and `workdir/<name>.params.yaml`."""

    def __init__(self, workdir: Path, node_name: str = "preflow_observer", spin_period: float = 0.01):
        import rclpy

        self.workdir = Path(workdir)
        self.lease = DomainLease()
        self.domain_id = self.lease.domain_id
        self.procs: dict[str, subprocess.Popen] = {}  # name -> its latest process
        self._started: list[tuple[str, subprocess.Popen]] = []  # every process, restarts included
        self._saved_env = _join_graph(self.domain_id)
        self.context = rclpy.Context()
        self.observer = None
        try:
            rclpy.init(context=self.context, domain_id=self.domain_id)
            self.observer = Observer(self.context, node_name, spin_period)
        except BaseException:
            self._shut_down()
            raise

    def env(self, torch_threads: int | None = None, **extra: str) -> dict:
        """The environment of a child process on this graph (`processes.localhost_env`)."""
        threads = {"OMP_NUM_THREADS": str(torch_threads)} if torch_threads else {}
        return localhost_env(self.domain_id, **threads, **extra)

    def start(self, name: str, params: dict, torch_threads: int | None = None, executable: Path | None = None,
              extra_env: dict | None = None, ros_args: tuple = ()) -> subprocess.Popen:
        """Node `name` (its module, or an installed `executable` as `ros2 run` runs it) on this graph."""
        proc = start_node(name, params, self.env(torch_threads, **(extra_env or {})), self.workdir,
                          self.log_path(name), executable, ros_args)
        self.procs[name] = proc
        self._started.append((name, proc))
        return proc

    def stop(self, name: str) -> int:
        return stop_node(self.procs[name])

    def stop_all(self) -> dict[str, int]:
        """SIGINT to every node still running (bags and .rrd finalised); exit code by name."""
        return {name: stop_node(proc) for name, proc in self._started}

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def log_path(self, name: str) -> Path:
        return self.workdir / f"{name}.log"

    def log(self, name: str) -> str:
        return self.log_path(name).read_text(errors="replace") if self.log_path(name).exists() else ""

    def close(self) -> None:
        self.stop_all()
        self._shut_down()

    def _shut_down(self) -> None:
        import rclpy

        # The observer's node goes before its context: its DDS participant (and a TRANSIENT_LOCAL
        # event it published) must not outlive this graph and reach the next one on this domain id.
        if self.observer is not None:
            self.observer.close()
        rclpy.try_shutdown(context=self.context)
        _restore_env(self._saved_env)
        self.lease.close()

    def __enter__(self) -> "PrivateGraph":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _join_graph(domain_id: int) -> dict:
    """Point this process's own participant at the private graph; returns what to restore."""
    saved = {key: os.environ.get(key) for key in OWN_ENV_KEYS}
    env = localhost_env(domain_id, base={})  # no ROS_LOCALHOST_ONLY: deprecated, overrides the range
    for key in OWN_ENV_KEYS:
        os.environ.pop(key, None)
        if key in env:
            os.environ[key] = env[key]
    return saved


def _restore_env(saved: dict) -> None:
    for key, value in saved.items():
        os.environ.pop(key, None)
        if value is not None:
            os.environ[key] = value
