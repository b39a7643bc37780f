"""Benchmarks of the training update and of action generation (paper App. timing protocol).

    preflow bench --json bench.json                     # paper size: obs 37, chunk 5x5, batch 256, 10 x 4x512
    preflow bench --size tiny                           # seconds; what the CI smoke test runs
    preflow bench --flow-steps 5,10,20,50,100 --calls 10
    preflow bench --profile --methods preflow           # where an update's time goes, by kind of op

For each method (PReFlow, QAM, the Gaussian editor), in a fresh subprocess: 5 warm-up calls, then the
median of `--calls` timed calls of the critic gradient, the actor gradient and the full update; the
FLOPs each performs (counted with torch's FlopCounterMode, not estimated) and the achieved fraction of
this machine's measured dense-matmul peak. Then obs -> chunk latency (p50/p99) for K in {1, 4, 8}.
With `--profile`, each method's full update also runs under torch.profiler and its time is split by
kind of op. Timings are reported, never asserted.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

HELP = "time training updates (PReFlow, QAM, editor) and action generation"
SIZES = {"paper": {"hidden": (512, 512, 512, 512), "critics": 10, "batch": 256},
         "tiny": {"hidden": (32, 32), "critics": 2, "batch": 16}}
METHODS = {"preflow": {"method": "preflow"}, "qam": {"method": "qam"},
           "editor": {"method": "editor", "edit_scale": 0.2}}


def timed(fn, warmup: int, calls: int) -> float:
    """Median seconds per call after warm-up; on a GPU each call is bracketed by device synchronisation."""
    sync = torch.cuda.synchronize if torch.cuda.is_available() else (lambda: None)
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(calls):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def counted_flops(fn) -> int:
    """FLOPs of every matmul-like aten op `fn` dispatches (torch's own per-op formulas). A plain dispatch
    mode, because FlopCounterMode's module tracker breaks on the nested autograd.grad calls."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils.flop_counter import flop_registry

    class Counter(TorchDispatchMode):
        total = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            packet = func._overloadpacket
            if packet in flop_registry:  # the registry's wrapper turns tensors into shapes itself
                Counter.total += flop_registry[packet](*args, **(kwargs or {}), out_val=out)
            elif packet is getattr(torch.ops.mkldnn, "_linear_pointwise", None):  # fused linear (networks.py)
                x, weight = args[0], args[1]
                Counter.total += 2 * x.numel() * weight.shape[0]  # 2 M K N for x (M, K), weight (N, K)
            return out

    with Counter():
        fn()
    return int(Counter.total)


# profiler op -> kind of work; any other aten/mkldnn op is "elementwise and other ops".
OP_KINDS = {**dict.fromkeys(("aten::addmm", "aten::mm", "aten::bmm", "aten::baddbmm"), "matmul"),
            "mkldnn::_linear_pointwise": "matmul with fused GELU (oneDNN)",
            **dict.fromkeys(("aten::gelu", "aten::gelu_", "aten::gelu_backward"), "GELU (forward + backward)"),
            **dict.fromkeys(("aten::native_layer_norm", "aten::native_layer_norm_backward"), "LayerNorm"),
            **dict.fromkeys(("aten::copy_", "aten::cat", "aten::clone", "aten::contiguous"), "copies and concat")}


def profile_update(fn, calls: int = 5) -> dict[str, float]:
    """Milliseconds per call of `fn` by kind of op (self time of aten ops, torch.profiler), plus the Adam
    step's total and the time outside aten ops (Python, autograd bookkeeping, the profiler itself)."""
    from torch.profiler import ProfilerActivity, profile

    for _ in range(3):
        fn()
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            fn()
    wall_ms = 1000 * (time.perf_counter() - t0) / calls
    kinds: dict[str, float] = {}
    adam_ms = 0.0
    for event in prof.key_averages():
        if event.key.startswith("Optimizer.step"):
            adam_ms += event.cpu_time_total / 1000 / calls
        elif event.key.startswith(("aten::", "mkldnn::")):
            kind = OP_KINDS.get(event.key, "elementwise and other ops")
            kinds[kind] = kinds.get(kind, 0.0) + event.self_cpu_time_total / 1000 / calls
    in_ops = sum(kinds.values())
    return {"wall_ms": wall_ms, **dict(sorted(kinds.items(), key=lambda kv: -kv[1])),
            "outside aten ops (Python, autograd, profiler)": max(wall_ms - in_ops, 0.0),
            "of which the Adam step": adam_ms}


def matmul_peak_gflops(device: str = "cpu", n: int = 2048, calls: int = 10) -> float:
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    return 2 * n ** 3 / timed(lambda: a @ b, 2, calls) / 1e9


def _agent_and_batch(method: str, size: str, flow_steps: int, obs_dim=37, action_dim=5, horizon=5,
                     device: str = "cpu"):
    from trainer.agents import make_agent
    from trainer.bench_step import synthetic_batch
    from trainer.config import AgentConfig

    s = SIZES[size]
    cfg = AgentConfig(hidden=s["hidden"], num_critics=s["critics"], flow_steps=flow_steps, horizon=horizon,
                      **METHODS[method])
    agent = make_agent(obs_dim, action_dim, cfg).to(device)
    batch = {k: v.to(device) for k, v in synthetic_batch(obs_dim, action_dim * horizon, s["batch"]).items()}
    return agent, batch


def compile_networks(agent) -> None:
    """torch.compile every MLP's and ensemble's forward (Inductor); sampling rollouts stay eager."""
    from trainer.networks import MLP, EnsembleMLP

    for module in agent.modules():
        if isinstance(module, (MLP, EnsembleMLP)):
            module.forward = torch.compile(module.forward, dynamic=False)


def measure_update(method: str, flow_steps: int, size: str = "paper", calls: int = 30, profile: bool = False,
                   compile: bool = False, device: str = "cpu") -> dict:
    """The numbers for one method; runs inside its own subprocess."""
    from trainer.update import make_optimizer, update_step

    torch.manual_seed(0)
    agent, batch = _agent_and_batch(method, size, flow_steps, device=device)
    opt = make_optimizer(agent)
    if compile:
        compile_networks(agent)

    def critic_grad():
        opt.zero_grad(set_to_none=True)
        agent.critic_loss(batch)[0].backward()

    def actor_grad():
        opt.zero_grad(set_to_none=True)
        agent.actor_loss(batch)[0].backward()

    def full():
        update_step(agent, opt, batch, validate=False)

    out = {"method": method, "flow_steps": flow_steps, "compiled": compile}
    for name, fn in (("critic_grad", critic_grad), ("actor_grad", actor_grad), ("full_update", full)):
        out[f"{name}_ms"] = 1000 * timed(fn, 5, calls)
        out[f"{name}_gflop"] = counted_flops(fn) / 1e9
    out["full_update_gflops_per_s"] = out["full_update_gflop"] / (out["full_update_ms"] / 1000)
    if profile:
        out["profile_ms"] = profile_update(full, calls=min(calls, 5))
    return out


def measure_latency(size: str, ks=(1, 4, 8), calls: int = 1000, device: str = "cpu") -> list[dict]:
    from trainer.policy import Policy

    rows = []
    for k in ks:
        agent, _ = _agent_and_batch("preflow", size, 10, obs_dim=28, device=device)
        agent.eval()
        policy = Policy(agent, {"env": "cube-single-play-singletask-task1-v0"}, device=device, num_proposals=k)
        obs = np.zeros(28, np.float32)
        for _ in range(20):
            policy.decide(obs)
        lat = []
        for _ in range(calls):
            t0 = time.perf_counter()
            policy.decide(obs)
            lat.append(time.perf_counter() - t0)
        rows.append({"K": k, "p50_ms": 1000 * float(np.percentile(lat, 50)),
                     "p99_ms": 1000 * float(np.percentile(lat, 99)), "calls": calls})
    return rows


def _in_subprocess(method: str, flow_steps: int, threads: int, options: dict) -> dict:
    code = (f"import json, torch; torch.set_num_threads({threads}) if {threads} else None; "
            f"from trainer.bench import measure_update; "
            f"print(json.dumps(measure_update({method!r}, {flow_steps}, **{options!r})))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=3600)
    if r.returncode != 0:
        raise RuntimeError(f"bench subprocess for {method} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def markdown(result: dict) -> str:
    lines = [f"Device: {result['device']}, torch threads {result['threads']}, size {result['size']}; "
             f"measured matmul peak {result['matmul_peak_gflops']:.1f} GFLOP/s.", "",
             "| method | flow steps | critic grad (ms) | actor grad (ms) | full update (ms) | GFLOP/update | "
             "% of peak |", "|---|---|---|---|---|---|---|"]
    for r in result["updates"]:
        name = r["method"] + (" (compiled)" if r.get("compiled") else "")
        lines.append(f"| {name} | {r['flow_steps']} | {r['critic_grad_ms']:.1f} | {r['actor_grad_ms']:.1f} | "
                     f"{r['full_update_ms']:.1f} | {r['full_update_gflop']:.2f} | "
                     f"{100 * r['full_update_gflops_per_s'] / result['matmul_peak_gflops']:.0f} |")
    profiled = [r for r in result["updates"] if "profile_ms" in r]
    if profiled:
        kinds = list(dict.fromkeys(k for r in profiled for k in r["profile_ms"] if k != "wall_ms"))
        lines += ["", "Full update under torch.profiler, ms per update (share of the profiled wall time):", "",
                  "| " + " | ".join(["kind of work"] + [f"{r['method']} ({r['flow_steps']} steps)" for r in profiled])
                  + " |", "|---" * (len(profiled) + 1) + "|"]
        for kind in ["wall_ms", *kinds]:
            cells = []
            for r in profiled:
                ms = r["profile_ms"].get(kind, 0.0)
                cells.append(f"{ms:.1f} ({100 * ms / r['profile_ms']['wall_ms']:.0f}%)")
            lines.append(f"| {'profiled wall time' if kind == 'wall_ms' else kind} | " + " | ".join(cells) + " |")
    lines += ["", "| K | p50 (ms) | p99 (ms) | calls |", "|---|---|---|---|"]
    lines += [f"| {r['K']} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {r['calls']} |" for r in result["latency"]]
    return "\n".join(lines)


def add_arguments(p) -> None:
    p.add_argument("--size", choices=sorted(SIZES), default="paper")
    p.add_argument("--methods", default="preflow,qam,editor")
    p.add_argument("--flow-steps", default="10", help="comma-separated, e.g. 5,10,20,50,100")
    p.add_argument("--calls", type=int, default=30, help="timed calls per measurement (after 5 warm-up)")
    p.add_argument("--latency-calls", type=int, default=1000)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    p.add_argument("--profile", action="store_true", help="also split each full update by kind of op")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the networks for the update timings (slow start; no gain measured on CPU)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N] (timings synchronise the device)")
    p.add_argument("--json", help="write the results here")


def run(args) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"--device {args.device}: no CUDA device is visible to torch")
    steps = [int(s) for s in args.flow_steps.split(",")]
    options = {"size": args.size, "calls": args.calls, "profile": args.profile, "compile": args.compile,
               "device": args.device}
    updates = [_in_subprocess(m, n, args.threads, options) for n in steps for m in args.methods.split(",")]
    result = {"size": args.size, "threads": torch.get_num_threads(),
              "device": torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else "cpu",
              "matmul_peak_gflops": matmul_peak_gflops(args.device), "updates": updates,
              "latency": measure_latency(args.size, calls=args.latency_calls, device=args.device)}
    print(markdown(result))
    return result


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    print(json.dumps(run(parser.parse_args()), indent=2))
