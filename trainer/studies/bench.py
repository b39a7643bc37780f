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

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from trainer import networks
from trainer.agents import make_agent
from trainer.checkpoint import load_checkpoint
from trainer.command_runner import standalone
from trainer.config import CONFIG_DIR, AgentConfig
from trainer.data.dataset import ChunkSampler, load_task_datasets
from trainer.device import device_name, resolve_device
from trainer.errors import ConfigError
from trainer.execution import RTC_GUIDANCE
from trainer.machine import describe, describe_gpu, gpu_info, machine_info
from trainer.networks import MLP, EnsembleMLP
from trainer.policy import EMBEDDED_POLICY, Policy
from trainer.precision import compute_precision, fastest_kernels, gradient_cosines, resolve_precision
from trainer.studies.bench_step import synthetic_batch
from trainer.studies.markdown import table
from trainer.update import CapturedUpdate, make_optimizer, update_step

SIZES = {"paper": {"hidden": (512, 512, 512, 512), "critics": 10, "batch": 256, "obs_dim": 37},
         # the embedded policy's networks (trainer/configs/embedded/), cube-single observations
         "embedded": {"hidden": (256, 256, 256), "critics": 4, "batch": 256, "obs_dim": 28},
         # the cube-double recipe's networks (trainer/configs/embedded/cube-double-task1.yaml): 10 critics
         "cube-double": {"hidden": (256, 256, 256), "critics": 10, "batch": 256, "obs_dim": 37},
         "tiny": {"hidden": (32, 32), "critics": 2, "batch": 16, "obs_dim": 37}}
METHODS = {"preflow": {"method": "preflow"}, "qam": {"method": "qam"},
           "editor": {"method": "editor", "edit_scale": 0.2}}
# The reference row: the update as it was before the fast paths (fp32, tanh-GELU, every loss drawing its
# own samples, no fused oneDNN linear, no fused Adam), so each speed-up is a ratio within one run.
REFERENCE = {"precision": "fp32", "activation": "gelu_tanh", "reference": True}


def pipelined(fn, calls: int) -> float:
    """Seconds per call of `calls` calls issued back to back with one synchronisation at the end: a training
    loop's throughput on a GPU, where the host queues the next update while the device runs this one."""
    for _ in range(3):
        fn()
    synchronize_all()
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    synchronize_all()
    return (time.perf_counter() - t0) / calls


def synchronize_all() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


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


def matmul_peak_gflops(device: str = "cpu", n: int = 2048, calls: int = 10, precision: str = "fp32") -> float:
    """This machine's measured dense-matmul rate (an n x n product) at `precision` (fp32: TF32 as torch's
    default leaves it; bf16: bf16 inputs), the yardstick for an update's share of the hardware."""
    if torch.device(device).type == "cuda":
        n = max(n, 8192)  # a GPU needs a big product to reach its peak
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    a, b = torch.randn(n, n, device=device, dtype=dtype), torch.randn(n, n, device=device, dtype=dtype)
    return 2 * n ** 3 / timed(lambda: a @ b, 2, calls) / 1e9


def _agent_and_batch(method: str, size: str, flow_steps: int, obs_dim=None, action_dim=5, horizon=5,
                     device: str = "cpu", precision: str = "fp32", activation: str = "gelu_tanh"):
    s = SIZES[size]
    obs_dim = obs_dim or s["obs_dim"]
    cfg = AgentConfig(hidden=s["hidden"], num_critics=s["critics"], flow_steps=flow_steps, horizon=horizon,
                      precision=precision, activation=activation, **METHODS[method])
    agent = make_agent(obs_dim, action_dim, cfg).to(device)
    batch = {k: v.to(device) for k, v in synthetic_batch(obs_dim, action_dim * horizon, s["batch"]).items()}
    return agent, batch


def compile_networks(agent) -> None:
    """torch.compile every MLP's and ensemble's forward (Inductor); sampling rollouts stay eager."""
    for module in agent.modules():
        if isinstance(module, (MLP, EnsembleMLP)):
            module.forward = torch.compile(module.forward, dynamic=False)


def measure_update(method: str, flow_steps: int, size: str = "paper", calls: int = 30, profile: bool = False,
                   compile: bool = False, device: str = "cpu", precision: str = "fp32",
                   activation: str = "gelu_tanh", reference: bool = False) -> dict:
    """The numbers for one configuration; runs inside its own subprocess (so `reference` may switch the
    process's fused kernels off)."""
    torch.manual_seed(0)
    agent, batch = _agent_and_batch(method, size, flow_steps, device=device, precision=precision,
                                    activation=activation)
    if reference:
        networks._ONEDNN_LINEAR_GELU = False
    opt = make_optimizer(agent, fused=not reference)
    if compile:
        compile_networks(agent)

    def gradient(loss_fn):  # one loss's backward, on the kernels `update_step` picks (precision.fastest_kernels)
        opt.zero_grad(set_to_none=True)
        with fastest_kernels(precision, device):
            with compute_precision(precision, device):
                loss = loss_fn(batch)[0]
            loss.backward()

    def critic_grad():
        gradient(agent.critic_loss)

    def actor_grad():
        gradient(agent.actor_loss)

    def full():
        update_step(agent, opt, batch, validate=False, batched_samples=not reference)

    out = {"method": method, "size": size, "precision": precision, "activation": activation,
           "reference": reference, "flow_steps": flow_steps, "compiled": compile, "threads": torch.get_num_threads()}
    for name, fn in (("critic_grad", critic_grad), ("actor_grad", actor_grad), ("full_update", full)):
        out[f"{name}_ms"] = 1000 * timed(fn, 5, calls)
        out[f"{name}_gflop"] = counted_flops(fn) / 1e9
    out["full_update_gflops_per_s"] = out["full_update_gflop"] / (out["full_update_ms"] / 1000)
    if torch.device(device).type == "cuda" and not reference:
        out.update(measure_captured(method, size, flow_steps, device, precision, activation, calls,
                                    out["full_update_gflop"]))
    if profile:
        out["profile_ms"] = profile_update(full, calls=min(calls, 5))
    return out


def measure_captured(method: str, size: str, flow_steps: int, device: str, precision: str, activation: str,
                     calls: int, gflop: float) -> dict:
    """The update as training runs it on a GPU: one CUDA graph replay (trainer/update.py), timed per call and
    back to back (the throughput), on a fresh agent."""
    torch.manual_seed(0)
    agent, batch = _agent_and_batch(method, size, flow_steps, device=device, precision=precision,
                                    activation=activation)
    update = CapturedUpdate(agent, make_optimizer(agent, capturable=True), batch)
    step = lambda: update(batch)  # noqa: E731
    per_call = timed(step, 5, calls)
    throughput = pipelined(step, max(calls, 100))
    return {"captured_update_ms": 1000 * per_call, "captured_pipelined_ms": 1000 * throughput,
            "updates_per_s": 1 / throughput, "captured_gflops_per_s": gflop / throughput}


# What a decision costs per execution strategy (trainer/execution.py): hold and naive decide plainly;
# replace and rtc decide with a committed prefix of EXECUTION_DELAY actions (rtc: guided, a VJP per step).
EXECUTION_DELAY = 2


def measure_latency(size: str, ks=(1, 4, 8), calls: int = 1000, device: str = "cpu", precision: str = "fp32",
                    activation: str = "gelu_tanh", executions=("plain",)) -> list[dict]:
    prefix = {"plain": (None, 0.0), "replace": (np.zeros((EXECUTION_DELAY, 5), np.float32), 0.0),
              "rtc": (np.zeros((EXECUTION_DELAY, 5), np.float32), RTC_GUIDANCE)}
    rows = []
    for execution in executions:
        committed, guidance = prefix[execution]
        for k in ks:
            agent, _ = _agent_and_batch("preflow", size, 10, obs_dim=28, device=device, precision=precision,
                                        activation=activation)
            agent.eval()
            policy = Policy(agent, {"env": "cube-single-play-singletask-task1-v0"}, device=device, num_proposals=k)
            obs = np.zeros(28, np.float32)
            for _ in range(20):
                policy.decide(obs, committed, guidance)
            lat = []
            for _ in range(calls):
                t0 = time.perf_counter()
                policy.decide(obs, committed, guidance)
                lat.append(time.perf_counter() - t0)
            rows.append({"K": k, "size": size, "precision": precision, "activation": activation,
                         "execution": execution, "threads": torch.get_num_threads(),
                         "p50_ms": 1000 * float(np.percentile(lat, 50)),
                         "p99_ms": 1000 * float(np.percentile(lat, 99)), "calls": calls})
    return rows


def busy_process() -> subprocess.Popen:
    """One competing CPU-bound process (a pure-Python spin loop), as a shared robot computer has."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def _in_subprocess(method: str, flow_steps: int, threads: int, options: dict, contention: bool = False) -> dict:
    code = (f"import json, torch; torch.set_num_threads({threads}) if {threads} else None; "
            f"from trainer.studies.bench import measure_update; "
            f"print(json.dumps(measure_update({method!r}, {flow_steps}, **{options!r})))")
    busy = busy_process() if contention else None
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=3600)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    if r.returncode != 0:
        raise RuntimeError(f"bench subprocess for {method} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def update_configs(args) -> list[dict]:
    """One dict of measure_update options per row: for each size and thread count, the reference row,
    then every (precision, activation, method, flow steps)."""
    rows = []
    for size in args.size.split(","):
        for threads in [int(t) for t in args.threads.split(",")]:
            base = {"size": size, "threads": threads}
            if args.reference:
                rows += [{**base, **REFERENCE, "method": m, "flow_steps": n}
                         for n in _ints(args.flow_steps) for m in args.methods.split(",")]
            rows += [{**base, "precision": p, "activation": a, "reference": False, "method": m, "flow_steps": n}
                     for p in args.precision.split(",") for a in args.activation.split(",")
                     for n in _ints(args.flow_steps) for m in args.methods.split(",")]
    return rows


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",")]


def measure_rows(args) -> list[dict]:
    updates = []
    for row in update_configs(args):
        options = {"size": row["size"], "calls": args.calls, "profile": args.profile, "compile": args.compile,
                   "device": args.device, "precision": row["precision"], "activation": row["activation"],
                   "reference": row["reference"]}
        out = _in_subprocess(row["method"], row["flow_steps"], row["threads"], options)
        if args.contention:
            busy = _in_subprocess(row["method"], row["flow_steps"], row["threads"], options, contention=True)
            out["contended_full_update_ms"] = busy["full_update_ms"]
            out["contention_slowdown"] = busy["full_update_ms"] / out["full_update_ms"]
        updates.append(out)
    for out in updates:  # speed-up against the reference row of the same method, size, steps and threads
        ref = [r for r in updates if r["reference"] and all(r[k] == out[k] for k in
                                                             ("method", "size", "flow_steps", "threads"))]
        if ref:
            out["speedup_vs_reference"] = ref[0]["full_update_ms"] / out["full_update_ms"]
    return updates


def measure_train_loop(args) -> list[dict]:
    """Gradient steps per hour of `preflow train` itself (sampling, update, logging, checkpointing) at the
    embedded policy's config, offline phase, no evaluation, one fresh process per precision."""
    import tempfile

    rows = []
    for precision in args.precision.split(","):
        for activation in args.activation.split(","):
            with tempfile.TemporaryDirectory() as out:
                cmd = [sys.executable, "-m", "trainer.cli", "train", "--config",
                       str(CONFIG_DIR / "embedded" / "cube-single-task1.yaml"), "--dataset-path", args.dataset_path,
                       "--steps", str(args.train_loop), "--out", out, "--precision", precision, "--no-progress",
                       f"--agent.activation={activation}", "--eval_episodes=0", "--threads", args.threads.split(",")[0]]
                r = subprocess.run(cmd, capture_output=True, text=True, timeout=7200)
                if r.returncode != 0:
                    raise RuntimeError(f"train loop ({precision}) failed:\n{r.stderr[-2000:]}")
                summary = json.loads((Path(out) / "summary.json").read_text())
            rows.append({"precision": precision, "activation": activation, "steps": args.train_loop,
                         "wall_s": summary["wall_time_s"],
                         "steps_per_hour": 3600 * args.train_loop / summary["wall_time_s"]})
    return rows


def measure_equivalence(checkpoint: str | None, dataset_path: str, states: int = 256, proposals: int = 32,
                        seed: int = 0) -> dict:
    """fp32 vs bf16 on a trained checkpoint and real data: per-module gradient cosine similarity of one
    full update on a fixed batch (same noise at both precisions), and how well the critic's ranking of
    K proposals per state survives bf16 (Spearman per state, and how often the argmax agrees)."""
    agent, config = load_checkpoint(checkpoint or EMBEDDED_POLICY)
    train, _ = load_task_datasets(config["env"], dataset_path)
    sampler = ChunkSampler.from_arrays(train, agent.cfg.horizon, agent.cfg.discount)
    batch = sampler.sample(256, torch.Generator().manual_seed(seed))
    cosines = gradient_cosines(agent, batch, seed)
    obs = sampler.sample(states, torch.Generator().manual_seed(seed + 1))["observations"]
    obs_k = obs.repeat_interleave(proposals, dim=0)
    with torch.no_grad():
        acts = agent.propose(obs_k, torch.randn(obs_k.shape[0], agent.chunk_dim, generator=torch.Generator()
                                                .manual_seed(seed + 2)))
        q = {}
        for precision in ("fp32", "bf16"):
            with compute_precision(precision):
                q[precision] = agent.q_mean(obs_k, acts).view(states, proposals)
    ranks = {p: v.argsort(1).argsort(1).double() for p, v in q.items()}
    centred = {p: r - r.mean(1, keepdim=True) for p, r in ranks.items()}
    spearman = (centred["fp32"] * centred["bf16"]).sum(1) / (centred["fp32"].norm(dim=1) * centred["bf16"].norm(dim=1))
    return {"checkpoint": str(checkpoint or "embedded"), "states": states, "proposals": proposals,
            "grad_cosine": cosines, "spearman_mean": float(spearman.mean()), "spearman_min": float(spearman.min()),
            "argmax_agreement": float((q["fp32"].argmax(1) == q["bf16"].argmax(1)).double().mean()),
            "q_abs_diff_mean": float((q["fp32"] - q["bf16"]).abs().mean()),
            "q_spread_mean": float((q["fp32"].max(1).values - q["fp32"].min(1).values).mean())}


def _update_row(r: dict, captured: bool) -> list[str]:
    name = r["method"] + (" (compiled)" if r.get("compiled") else "") + (" **reference**" if r["reference"] else "")
    graph = ([f"{r['captured_update_ms']:.2f}", f"{r['captured_pipelined_ms']:.2f}", f"{r['updates_per_s']:.0f}"]
             if "captured_update_ms" in r else ["", "", ""] if captured else [])
    return [name, r["size"], r["threads"], r["precision"], r["activation"], r["flow_steps"],
            f"{r['critic_grad_ms']:.1f}", f"{r['actor_grad_ms']:.1f}", f"{r['full_update_ms']:.2f}", *graph,
            f"{100 * r['peak_share']:.1f}" if "peak_share" in r else "",
            f"{r['speedup_vs_reference']:.2f}x" if "speedup_vs_reference" in r else "",
            f"{r['full_update_gflop']:.2f}",
            f"{r['contended_full_update_ms']:.1f} ({r['contention_slowdown']:.1f}x)" if "contention_slowdown" in r
            else ""]


def _profile_share(profile_ms: dict, kind: str) -> str:
    ms = profile_ms.get(kind, 0.0)
    return f"{ms:.1f} ({100 * ms / profile_ms['wall_ms']:.0f}%)"


def markdown(result: dict) -> str:
    peaks = result.get("matmul_peaks_gflops") or {"fp32": result["matmul_peak_gflops"]}
    gpu = result.get("gpu")
    lines = [f"Machine: {describe(result.get('machine'))}.",
             f"Device: {describe_gpu(gpu) if gpu else result['device']}; measured matmul peak "
             + ", ".join(f"{v:,.0f} GFLOP/s ({p})" for p, v in peaks.items()) + ".", ""]
    captured = any("captured_update_ms" in r for r in result["updates"])
    header = ["method", "size", "threads", "precision", "activation", "flow steps", "critic grad (ms)",
              "actor grad (ms)", "full update (ms)",
              *(["captured graph (ms)", "back to back (ms)", "updates/s"] if captured else []),
              "% of matmul peak", "speed-up", "GFLOP/update", "under load (ms, slowdown)"]
    lines += table(header, (_update_row(r, captured) for r in result["updates"]))
    profiled = [r for r in result["updates"] if "profile_ms" in r]
    if profiled:
        kinds = list(dict.fromkeys(k for r in profiled for k in r["profile_ms"] if k != "wall_ms"))
        lines += ["", "Full update under torch.profiler, ms per update (share of the profiled wall time):", "",
                  *table(["kind of work", *(_row_label(r) for r in profiled)],
                         ([("profiled wall time" if kind == "wall_ms" else kind),
                           *(_profile_share(r["profile_ms"], kind) for r in profiled)]
                          for kind in ["wall_ms", *kinds]))]
    if result.get("train_loop"):
        lines += ["", *table(["`preflow train` (embedded config)", "activation", "steps", "wall (s)", "steps per hour"],
                             ([r["precision"], r["activation"], r["steps"], f"{r['wall_s']:.0f}",
                               f"{r['steps_per_hour']:.0f}"] for r in result["train_loop"]))]
    eq = result.get("equivalence")
    if eq:
        lines += ["", f"fp32 vs bf16 on {eq['checkpoint']} ({eq['states']} dataset states, K = {eq['proposals']}):",
                  "", *table(["measure", "value"], [
                      *([f"gradient cosine, {name}", f"{v:.4f}"] for name, v in eq["grad_cosine"].items()),
                      ["Spearman of Q ranking (mean / min over states)",
                       f"{eq['spearman_mean']:.4f} / {eq['spearman_min']:.4f}"],
                      ["argmax agreement", f"{eq['argmax_agreement']:.3f}"],
                      ["mean abs Q difference / mean Q spread over proposals",
                       f"{eq['q_abs_diff_mean']:.4f} / {eq['q_spread_mean']:.4f}"]])]
    lines += ["", *table(["K", "size", "precision", "activation", "execution", "threads", "p50 (ms)", "p99 (ms)",
                          "calls"],
                         ([r["K"], r["size"], r["precision"], r["activation"], r.get("execution", "plain"),
                           r["threads"], f"{r['p50_ms']:.2f}", f"{r['p99_ms']:.2f}", r["calls"]]
                          for r in result["latency"]))]
    return "\n".join(lines)


def _row_label(r: dict) -> str:
    return f"{r['method']} {r['size']} {r['precision']} {r['activation']} ({r['flow_steps']} steps, {r['threads']} thr)"


def add_arguments(p) -> None:
    p.add_argument("--size", default="paper", help=f"comma-separated of {', '.join(SIZES)}")
    p.add_argument("--methods", default="preflow,qam,editor")
    p.add_argument("--precision", default="fp32", help="comma-separated of fp32, bf16")
    p.add_argument("--activation", default="gelu_tanh", help="comma-separated of gelu_tanh, gelu")
    p.add_argument("--no-reference", dest="reference", action="store_false",
                   help="skip the plain fp32 reference row (no fused kernels, unbatched samples)")
    p.add_argument("--flow-steps", default="10", help="comma-separated, e.g. 5,10,20,50,100")
    p.add_argument("--calls", type=int, default=30, help="timed calls per measurement (after 5 warm-up)")
    p.add_argument("--latency-calls", type=int, default=1000)
    p.add_argument("--executions", default="plain",
                   help="decision latency per execution strategy, comma-separated of plain (hold, naive), "
                        f"replace, rtc (the last two with a committed prefix of {EXECUTION_DELAY} actions)")
    p.add_argument("--threads", default="0", help="torch threads, comma-separated (0 = torch default)")
    p.add_argument("--contention", action="store_true",
                   help="repeat each update row beside one busy process of its own and report the slowdown")
    p.add_argument("--train-loop", type=int, default=0, metavar="STEPS",
                   help="also time STEPS steps of `preflow train` (embedded config) per precision; "
                        "needs --dataset-path")
    p.add_argument("--dataset-path", default=None, help="dataset for --train-loop and --equivalence")
    p.add_argument("--equivalence", nargs="?", const="embedded", default=None, metavar="CHECKPOINT",
                   help="also compare fp32 and bf16 on a checkpoint (default the embedded policy) and dataset "
                        "states: gradient cosines, Q-ranking agreement; needs --dataset-path")
    p.add_argument("--profile", action="store_true", help="also split each full update by kind of op")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the networks for the update timings (slow start; no gain measured on CPU)")
    p.add_argument("--device", default="cpu", metavar="cpu|cuda|cuda:N|auto",
                   help="where to time (default cpu). On a GPU each update row adds the captured CUDA graph's time "
                        "per call and back to back (updates/s), and decisions move obs and noise to it")


def run(args) -> dict:
    sizes = args.size.split(",")
    unknown = [s for s in sizes if s not in SIZES]
    if unknown:
        raise ConfigError(f"unknown --size {unknown}; choose from {', '.join(SIZES)}")
    for p in args.precision.split(","):
        resolve_precision(p, args.device)  # a one-line error for an unknown or unsupported precision
    if (args.train_loop or args.equivalence) and not args.dataset_path:
        raise ConfigError("--train-loop and --equivalence need --dataset-path (a cube-single play dataset)")
    threads = _ints(args.threads)
    if threads[0]:
        torch.set_num_threads(threads[0])
    args.device = device_name(resolve_device(args.device))  # a one-line error for a device this machine lacks
    updates = measure_rows(args)
    peaks = {p: matmul_peak_gflops(args.device, precision=p) for p in args.precision.split(",")}
    for row in updates:  # the share of this device's own matmul rate at the row's precision
        rate = row.get("captured_gflops_per_s", row["full_update_gflops_per_s"])
        row["peak_share"] = rate / peaks.get(row["precision"], peaks[next(iter(peaks))])
    latency = [row for p in args.precision.split(",") for a in args.activation.split(",")
               for row in measure_latency(sizes[0], calls=args.latency_calls, device=args.device, precision=p,
                                          activation=a, executions=args.executions.split(","))]
    result = {"size": args.size, "threads": threads, "machine": machine_info(threads[0] or None),
              "device": args.device, "gpu": gpu_info(args.device),
              "matmul_peak_gflops": peaks.get("fp32") or next(iter(peaks.values())), "matmul_peaks_gflops": peaks,
              "updates": updates, "latency": latency,
              "train_loop": measure_train_loop(args) if args.train_loop else [],
              "equivalence": (measure_equivalence(None if args.equivalence == "embedded" else args.equivalence,
                                                  args.dataset_path) if args.equivalence else None)}
    print(markdown(result))
    return result


main = standalone("trainer.studies.bench")  # also `preflow bench`


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
