"""Run the whole system: sim_bridge and policy_node as separate processes over real ROS 2 topics.

    preflow demo                                  # 5 lockstep episodes of cube-single, embedded policy
    preflow demo --episodes 20 --seed 100 --out /tmp/demo --checkpoint runs/preflow/checkpoint
    preflow demo --observation-spec standard --command-interface twist   # the same episodes as a robot's topics

Both nodes run on a private ROS graph (a leased ROS_DOMAIN_ID, localhost-only DDS). Writes
<out>/bags/episode_NNNN.mcap (one per episode), <out>/preflow.rrd (Rerun) and <out>/logs/;
prints the success rate and the policy node's obs-in -> chunk-out latency p50/p99.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from preflow_ros.policy_params import BY_NAME
from trainer.errors import ConfigError, UserError
from trainer.execution import STRATEGIES, execution_strategy

HELP = "run sim_bridge + policy_node over ROS 2 (lockstep episodes, bags + .rrd written)"
STARTUP_TIMEOUT_S = 120.0
# Lockstep through standard topics: the bridge publishes each state before its /clock and waits for the command,
# so a decision tick can wait for its state as long as it takes; the bound only matters if the state were lost.
LOCKSTEP_OBSERVATION_WAIT_S = 2.0


class DemoError(UserError, ValueError):
    """The demo could not complete (a node died or stalled); the message points at its log."""


def add_arguments(p) -> None:
    p.add_argument("--episodes", type=int, default=5, help="episodes to run (default 5)")
    p.add_argument("--out", default="preflow_demo", help="output directory (default ./preflow_demo)")
    p.add_argument("--seed", type=int, default=0, help="base seed: episode i uses seed + i (default 0)")
    p.add_argument("--checkpoint", default=None, help="a shipped policy's name (see preflow eval --list-policies) "
                                                      "or a checkpoint directory (default: the embedded policy)")
    p.add_argument("--num-proposals", type=int, default=0, metavar="K", help=BY_NAME["num_proposals"].description)
    p.add_argument("--env", default=None, help="env (default: the checkpoint's own task)")
    p.add_argument("--inference-delay", type=int, default=None, metavar="D",
                   help="run the bridge in real time with the policy answering D control periods after each "
                        "observation (emulated: min_decision_ms = (D - 0.5) periods); default: lockstep")
    p.add_argument("--execution", default="naive", choices=STRATEGIES,
                   help="with --inference-delay: the execution strategy (docs/realtime.md; default naive)")
    p.add_argument("--observation-spec", default="flat", metavar="SPEC",
                   help=BY_NAME["observation_spec"].description + "; with a spec the node runs on the bridge's /clock "
                                                                  "(use_sim_time). Default flat")
    p.add_argument("--command-interface", default="chunk", choices=("chunk", "twist"),
                   help="what the policy sends the bridge: action chunks (default) or a TwistStamped per tick "
                        "(needs --observation-spec)")
    p.add_argument("--no-rerun", action="store_true", help="do not write the .rrd")
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")


def _policy_env(checkpoint: str | None) -> str:
    from trainer.checkpoint import read_config
    from trainer.policy import EMBEDDED_POLICY

    return read_config(checkpoint or EMBEDDED_POLICY)["env"]


def _log_tail(path: Path, lines: int = 15) -> str:
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) if path.exists() else "(no log)"


def _wait(g, until, timeout: float, what: str) -> None:
    """Spin the graph's observer until `until()`; a node exiting or the deadline is a DemoError."""
    deadline = time.monotonic() + timeout
    while not until():
        for name, proc in g.procs.items():
            if proc.poll() is not None:
                raise DemoError(f"{name} exited with code {proc.returncode} while {what}; "
                                f"log {g.log_path(name)}:\n{_log_tail(g.log_path(name))}")
        if time.monotonic() > deadline:
            raise DemoError(f"timed out after {timeout:.0f} s while {what}; logs in {g.workdir}")
        g.observer.spin_once(0.1)


def _run_episodes(g, episodes: int, timeout: float) -> list[dict]:
    from tqdm import tqdm

    monitor = g.observer
    bar = tqdm(total=episodes, desc="demo episodes", unit="ep")
    try:
        _wait(g, lambda: monitor.events, STARTUP_TIMEOUT_S, "starting the nodes")
        shown = 0
        def progress() -> bool:
            nonlocal shown
            for e in monitor.ends()[shown:]:
                bar.write(f"  episode {e['episode']} seed {e['seed']}: {'success' if e['success'] else 'failure'}, "
                          f"return {e['return']:.1f}, length {e['length']}")
                bar.update(1)
                shown += 1
            return monitor.finished()
        _wait(g, progress, timeout, "running episodes")
    finally:
        bar.close()
    return monitor.ends()


@dataclass
class DemoOptions:
    episodes: int = 5
    out: str = "preflow_demo"
    seed: int = 0
    checkpoint: str | None = None       # a shipped policy's name or a directory; None = the embedded default
    env: str | None = None              # None = the checkpoint's own task
    rerun: bool = True                  # write <out>/preflow.rrd
    timeout: float = 600.0              # seconds per episode before giving up
    num_proposals: int = 0              # K override (0 = the checkpoint's)
    inference_delay: int | None = None  # None: lockstep; d: real time with d control periods of delay
    execution: str | None = None        # hold | naive | replace | rtc (real time only)
    observation_spec: str = "flat"      # flat | standard | a spec YAML path
    command_interface: str = "chunk"    # chunk | twist


def serve(o: DemoOptions) -> dict:
    """sim_bridge + policy_node as processes on a private localhost graph, `o.episodes` episodes; returns
    the summary (success, latency, bags, the .rrd)."""
    from preflow_ros.graph.private_graph import PrivateGraph
    from trainer.checkpoint import resolve_checkpoint

    if o.episodes < 1:
        raise ConfigError("--episodes must be >= 1")
    out = Path(o.out).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    env_name = o.env or _policy_env(o.checkpoint)
    rrd = out / "preflow.rrd" if o.rerun else None
    policy_params = {"checkpoint": str(resolve_checkpoint(o.checkpoint).resolve()) if o.checkpoint else "",
                     "record_dir": str(out / "bags"), "rerun_mode": "off" if rrd is None else "file",
                     "rerun_path": str(rrd or ""), "seed": o.seed, "stats_period": 5.0,
                     "num_proposals": o.num_proposals}
    bridge_params = {"env": env_name, "mode": "lockstep", "seed": o.seed, "episodes": o.episodes}
    if o.inference_delay is not None:
        policy_params, bridge_params = realtime_params(policy_params, bridge_params, o.inference_delay, o.execution)
    policy_params, bridge_params = robot_params(policy_params, bridge_params, o, env_name)
    with PrivateGraph(out / "logs", node_name="preflow_demo_monitor") as g:  # logs/<node>.log
        g.observer.follow_events()
        g.observer.follow_diagnostics()
        try:
            for name, params in (("policy_node", policy_params), ("sim_bridge", bridge_params)):
                g.start(name, params)
            mode = "lockstep" if o.inference_delay is None else f"real-time (d = {o.inference_delay}, {o.execution})"
            print(f"preflow demo: {o.episodes} {mode} episodes of {env_name}, seed {o.seed}, observation "
                  f"{o.observation_spec}, commands {o.command_interface}, ROS_DOMAIN_ID {g.domain_id} (localhost only)")
            ends = _run_episodes(g, o.episodes, o.timeout)
            g.observer.spin_once(0.5)  # the policy node publishes its diagnostics on the last end event
            latency = g.observer.diagnostics.get("policy_node", {})
        finally:
            codes = g.stop_all()  # SIGINT: bags and .rrd finalised
    return _summary(o, env_name, ends, latency, out, rrd, codes)


def run(args) -> dict:
    return serve(DemoOptions(args.episodes, args.out, args.seed, args.checkpoint, args.env, not args.no_rerun,
                             args.timeout, args.num_proposals, args.inference_delay, args.execution,
                             args.observation_spec, args.command_interface))


def robot_params(policy: dict, bridge: dict, o: DemoOptions, env_name: str) -> tuple[dict, dict]:
    """With an observation spec: the node reads the spec's topics on the bridge's sim clock, RELIABLE (each state
    must arrive for lockstep to be exact; a spec's sensor topics default to best effort), and commands the bridge
    through `command_interface`."""
    from preflow_ros.interface import topics
    from preflow_ros.interface.observation_spec import FLAT, load_spec
    from trainer.checkpoint import read_config
    from trainer.policy import EMBEDDED_POLICY

    if o.observation_spec == FLAT:
        if o.command_interface != "chunk":
            raise ConfigError(f"--command-interface {o.command_interface} needs --observation-spec (not flat)")
        return policy, bridge
    obs_dim = read_config(o.checkpoint or EMBEDDED_POLICY)["obs_dim"]
    spec = load_spec(o.observation_spec, env_name, obs_dim)
    policy = {**policy, "observation_spec": str(o.observation_spec), "command_interface": o.command_interface,
              "use_sim_time": True, **topics.qos_overrides(spec.sources, "subscription", reliability="reliable")}
    if o.inference_delay is None:  # lockstep: every decision waits for the state of its tick, however long
        policy["observation_wait"] = LOCKSTEP_OBSERVATION_WAIT_S
    return policy, {**bridge, "command_interface": o.command_interface}


def realtime_params(policy: dict, bridge: dict, delay: int, execution: str,
                    period_ms: float = 50.0) -> tuple[dict, dict]:
    """The parameters of a real-time run with an emulated inference delay of `delay` control periods: the
    policy answers half a period before the delay-th tick, and the bridge asks for the next chunk `delay`
    points early (`hold`: when its chunk is done), as trainer/execution.py's strategies do."""
    if delay < 0:
        raise ConfigError(f"--inference-delay must be >= 0, got {delay}")
    strategy = execution_strategy(execution)
    policy = {**policy, "execution": strategy.decides_as, "inference_delay": delay,
              "min_decision_ms": max(0.0, (delay - 0.5) * period_ms)}
    bridge = {**bridge, "mode": "realtime", "request_lead": strategy.request_lead(delay)}
    return policy, bridge


def _summary(o: DemoOptions, env_name, ends, latency, out: Path, rrd, codes) -> dict:
    bags = sorted(str(p) for p in (out / "bags").glob("episode_*.mcap"))
    successes = [bool(e["success"]) for e in ends]
    result = {"env": env_name, "episodes": len(ends), "seed": o.seed,
              "inference_delay": o.inference_delay, "execution": o.execution,
              "observation_spec": o.observation_spec, "command_interface": o.command_interface,
              "hold_ticks": [e.get("hold_ticks") for e in ends],
              "success_rate": sum(successes) / max(1, len(ends)), "successes": [int(s) for s in successes],
              "returns": [e["return"] for e in ends], "lengths": [e["length"] for e in ends],
              "latency_p50_ms": _float(latency.get("latency_p50_ms")),
              "latency_p99_ms": _float(latency.get("latency_p99_ms")),
              "chunks": int(latency.get("chunks", 0)), "bags": bags,
              "rrd": str(rrd) if rrd is not None and rrd.exists() else None, "exit_codes": codes}
    print(f"success rate {result['success_rate']:.2f} ({sum(successes)}/{len(ends)})  "
          f"latency p50 {result['latency_p50_ms']} ms  p99 {result['latency_p99_ms']} ms "
          f"over {result['chunks']} chunks")
    print(f"bags ({len(bags)}): {out / 'bags'}")
    for b in bags:
        print(f"  {b}")
    print(f"rerun: {result['rrd'] or 'not written'}")
    return result


def _float(v):
    return float(v) if v is not None else None
