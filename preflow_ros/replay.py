"""Replay recorded episode bags: re-check the policy's decisions, re-publish on ROS, export to Rerun.

    preflow replay bags/sample/episode_0000.mcap                 # re-run the recorded checkpoint + seed
    preflow replay bags/sample --checkpoint runs/x/checkpoint    # another checkpoint, every bag in a dir
    preflow replay episode_0000.mcap --publish --rate 2.0        # like `ros2 bag play`, twice as fast
    preflow replay episode_0000.mcap --rrd episode.rrd           # Rerun recording (open: rerun episode.rrd)
    preflow replay episode_0003.mcap.partial --recover           # finalise a crashed episode, then replay it
    preflow replay episode_0000.mcap --seed 7 --json diff.json   # a different seed: chunks must differ

The check runs the policy node's own runtime (`policy_runtime.PolicyRuntime`, from the recorded parameters and
execution strategy) on what the bag says the node was fed, in its order (`bags.timeline`): the episode's start
event (the seed), each decision's observation with its committed prefix's length, each hold; so a real-time
decision gets the prefix and the rate-limit reference it had. It reports per decision the max |Δ| between its
chunk (and prefix) and the recorded ones. The verdict is one of
  exact                        every chunk bit-identical (same checkpoint + seed on the same kernels)
  matches to float rounding    max |Δ| <= ROUNDING_TOLERANCE: another CPU's kernels round differently
  DIFFERS                      beyond it: another checkpoint, seed, K or delta, or a flipped selection
The bag records the machine it was served on (trainer/machine.py); replay says whether this one runs
the same kernels, so "not exact" on another CPU is expected and on the same one is a finding. When the
bag names its task and seed, the episode is also run again closed-loop in simulation, by the schedule its
executed_action shows (which decision's point ran at each tick, holds included) or, where it shows none, under
the recorded strategy and delay on trainer/execution.py's virtual clock, and its outcome (success, length)
compared with the recorded one. docs/replay.md#replay-as-it-ran has the whole of it.
"""
from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import torch

from preflow_ros.bags.layout import PARTIAL_SUFFIX, SUFFIX, BagError
from preflow_ros.bags.timeline import executed_schedule, read_timeline
from preflow_ros.bags.writer import sha256_file
from preflow_ros.interface.conversions import MessageRejected, event_msg, observation_msg
from preflow_ros.policy_params import recorded_params
from preflow_ros.policy_runtime import PolicyRuntime, load_policy
from trainer.envs import make_env
from trainer.execution import EXECUTION, Strategy, execution_strategy, hold_chunk, run_delayed_episode
from trainer.machine import describe, machine_info, same_kernels
from trainer.policy import EMBEDDED_POLICY
from trainer.precision import preferred_precision
from trainer.rollout import chunk_steps

HELP = "re-check, re-publish (like ros2 bag play) or export to Rerun a recorded episode bag"

# Largest max |Δ| per chunk still called float rounding. Chunks are actions in [-1, 1], where a float32 ulp is
# 6e-8..1.2e-7; rounding differences between CPU kernels (AVX2 vs AVX-512/AMX, MKL vs oneDNN paths) compound
# over 2 x 10 flow steps and the critic; measured 1.8e-7..3.6e-7 (docs/replay.md#exact-or-float-rounding).
# Anything that changes the computation (seed, checkpoint, K, delta, a different pick) moves chunks by > 1e-2.
ROUNDING_TOLERANCE = 1e-5


def add_arguments(p) -> None:
    p.add_argument("bag", help="episode bag (.mcap, .incomplete.mcap, .mcap.partial) or a directory of them")
    p.add_argument("--checkpoint", default=None,
                   help="checkpoint to re-run (default: the one recorded in the bag, else the embedded policy)")
    p.add_argument("--seed", type=int, default=None, help="policy seed (default: the episode's recorded seed)")
    p.add_argument("--no-check", action="store_true", help="skip re-running the policy")
    p.add_argument("--no-outcome", action="store_true", help="skip re-running the episode in simulation")
    p.add_argument("--publish", action="store_true", help="re-publish the bag's topics with the recorded timing")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor for --publish")
    p.add_argument("--topics", nargs="+", default=None, help="only publish these topics")
    p.add_argument("--wait-for-subscribers", type=float, default=2.0, metavar="S",
                   help="--publish: wait up to S seconds for subscribers before starting")
    p.add_argument("--rrd", default=None, help="write a Rerun .rrd (a directory when replaying several bags)")
    p.add_argument("--recover", action="store_true",
                   help="turn a crashed .mcap.partial into a valid .incomplete.mcap before replaying it")


def replay_policy(ep, checkpoint: str | None):
    """Load the checkpoint to re-run with the node's recorded overrides (K, delta, selection, precision), through
    the node's own mapping of its parameters (`policy_runtime.load_policy`); decisions re-run on the CPU."""
    recorded = ep.run.get("checkpoint", {})
    if checkpoint:
        path = Path(checkpoint)
    elif recorded.get("embedded", not recorded.get("path")):
        path = EMBEDDED_POLICY
    elif Path(recorded["path"]).is_dir():
        path = Path(recorded["path"])
    else:
        raise BagError(f"the recorded checkpoint {recorded['path']} is not on this machine; pass --checkpoint DIR")
    params = recorded_params(ep.run.get("params", {}))
    params.precision = preferred_precision(params.precision, "cpu", "the bag")
    # The recorded proposals say which K the node ran with; the parameter is the fallback.
    recorded_k = int(ep.proposals.shape[1]) if ep.proposals.ndim == 4 and len(ep.proposals) else None
    policy = load_policy(params, path, device="cpu", num_proposals=recorded_k)
    sha = sha256_file(Path(path) / "model.safetensors") if (Path(path) / "model.safetensors").exists() else ""
    return policy, {"path": str(path), "sha256": sha, "recorded_sha256": recorded.get("sha256"),
                    "matches_recording": bool(sha) and sha == recorded.get("sha256"),
                    "num_proposals": policy.num_proposals}


def _max_diff(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        return float("inf")  # e.g. another K or horizon: nothing to compare element-wise
    return float(np.abs(a - b).max()) if a.size else 0.0


class Replayer:
    """The node's runtime (`policy_runtime.PolicyRuntime`, built from the recorded parameters and strategy) fed
    what the bag says the node was fed, in its order: the start event, each decision's observation (with its
    committed prefix's length d), each hold. `notes` says what the bag could not tell it."""

    def __init__(self, ep, policy, seed: int, timeline):
        self.ep, self.timeline, self.notes = ep, timeline, []
        self.decision_obs = ep.decision_obs()  # the observation each recorded chunk answered
        params = recorded_params(ep.run.get("params", {}))
        self.runtime = PolicyRuntime.from_params(policy, params, warn=self.notes.append,
                                                 execution=self._strategy(params))
        self.fixed_delay = params.inference_delay >= 0
        self._start(seed)
        if self.runtime.strategy.commits and not timeline.has_committed:
            how = f"d = {params.inference_delay} (the parameter)" if self.fixed_delay else \
                "d inferred per decision from its recorded chunk"
            self.notes.append(f"recorded before bags kept each decision's committed prefix: prefixes rebuilt by "
                              f"the node's rule, {how}")

    def _strategy(self, params):
        """The strategy the bag names (its rules, as the node ran them), else its `execution` parameter's."""
        recorded = self.ep.run.get("execution")
        if not recorded:
            if "execution" not in self.ep.run.get("params", {}):
                self.notes.append("recorded before the node had an execution parameter: decisions re-run as naive")
            return execution_strategy(params.execution)
        try:
            strategy = Strategy(**recorded)
        except TypeError:  # another writer's record, or a damaged one: say so rather than guess
            raise BagError(f"{self.ep.path}: the execution record {recorded!r:.120} is not a strategy's") from None
        if EXECUTION.get(strategy.name) != strategy:
            self.notes.append(f"the bag's {strategy.name} is not today's {EXECUTION.get(strategy.name)}: re-run "
                              f"with the recorded rules")
        return strategy

    def _start(self, seed: int) -> None:
        start = self.timeline.start
        if start is None:  # a robot without episode events: the node's seed parameter ruled
            self.runtime.policy.reset(seed)
            self.runtime.dt_ns = round(self.ep.chunk_dt * 1e9) or self.runtime.dt_ns
            return
        self.runtime.on_event(event_msg({**start, "seed": int(seed)}))

    def send(self, sent, obs: np.ndarray | None = None):
        """One recorded chunk again: a hold, or the decision on `obs` (default: the one the bag recorded)."""
        rt, ep = self.runtime, self.ep
        if sent.is_hold:
            rt.hold(sent.stamp_ns, sent.reason or "hold")
            return None
        i = sent.decision
        obs = self.decision_obs[i] if obs is None else obs
        names = ep.obs_names if len(ep.obs_names) == len(obs) else rt.expected_labels
        return rt.answer(observation_msg(obs, names, sent.stamp_ns), self.delay(sent))

    def delay(self, sent) -> int | None:
        """d of a decision's committed prefix: the recorded prefix's length; else the node's parameter (None:
        the runtime's own); else, for a bag from before prefixes were recorded, the longest prefix of the
        recorded chunk the node's rule gives."""
        rt = self.runtime
        if sent.committed is not None:
            return len(sent.committed)
        if not rt.strategy.commits or self.fixed_delay:
            return None
        chunk = np.asarray(self.ep.chunks[sent.decision], dtype=np.float32)
        return max(d for d in range(rt.policy.horizon) if np.array_equal(chunk[:d], rt.committed(sent.stamp_ns, d)))


def reproduce(ep, checkpoint: str | None = None, seed: int | None = None, loaded=None) -> dict:
    """Re-run the node's decisions on the recorded observations, with their committed prefixes and the holds in
    between, through the node's runtime; per decision, how far its outputs are from the bag's. `loaded` is a
    (policy, checkpoint identity) pair from `replay_policy`, to reuse one policy."""
    policy, used = loaded or replay_policy(ep, checkpoint)
    # The node's thread count: a kernel may split its reductions differently with another.
    threads = (ep.run.get("machine") or {}).get("threads") or ep.run.get("params", {}).get("torch_threads")
    if threads:
        torch.set_num_threads(int(threads))
    seed = ep.policy_seed if seed is None else seed
    if seed is None:
        raise BagError(f"{ep.path}: no seed recorded; pass --seed")
    timeline = read_timeline(ep)
    replayer = Replayer(ep, policy, int(seed), timeline)
    steps = []
    for sent in timeline.sent:
        try:
            answer = replayer.send(sent)
        except MessageRejected as e:  # the runtime refused what the node accepted: that decision differs
            steps.append({"decision": sent.decision, "stamp_ns": sent.stamp_ns, "chunk_max_abs_diff": float("inf"),
                          "error": str(e)})
            continue
        if answer is not None:
            steps.append(_compare(ep, sent, answer))
    return _report(ep, used, int(seed), steps, replayer, timeline)


def _compare(ep, sent, answer) -> dict:
    """One re-run decision against the bag's record of it."""
    i, d = sent.decision, answer.decision
    row = {"decision": i, "stamp_ns": int(sent.stamp_ns), "chunk_max_abs_diff": _max_diff(answer.sent, ep.chunks[i]),
           "selected": d.selected}
    if sent.committed is not None:
        committed = answer.committed if answer.committed is not None else np.zeros((0, ep.chunks.shape[-1]))
        row["committed_max_abs_diff"] = _max_diff(committed, sent.committed)
    if i < len(ep.proposals):
        row["proposals_max_abs_diff"] = _max_diff(d.proposals, ep.proposals[i])
        row["q_values_max_abs_diff"] = _max_diff(d.q_values, ep.q_values[i])
        row["recorded_selected"] = int(ep.selected[i]) if i < len(ep.selected) else None
    return row


def _row_diff(row: dict) -> float:
    """A decision's difference: its chunk's, and its committed prefix's (the schedule the node decided on)."""
    return max(row["chunk_max_abs_diff"], row.get("committed_max_abs_diff", 0.0))


def _report(ep, used: dict, seed: int, steps: list[dict], replayer: Replayer, timeline) -> dict:
    diffs = [_row_diff(r) for r in steps]
    first = next((r["decision"] for r in steps if _row_diff(r) > 0), None)
    recorded_machine, here = ep.run.get("machine"), machine_info(torch.get_num_threads())
    same = same_kernels(recorded_machine, here)
    notes = []
    device = str(ep.run.get("params", {}).get("device", "cpu"))
    if not device.startswith("cpu"):  # GPU kernels round differently: low-bit differences are expected
        notes.append(f"recorded on {device}, re-run on cpu: bit-exact agreement is not expected")
    elif not same:
        notes.append(f"recorded on {describe(recorded_machine)}, re-run on {describe(here)}: other kernels, "
                     f"so float rounding may differ")
    if not used["matches_recording"]:
        notes.append("the checkpoint re-run is not the recorded one (sha256 differs)")
    flipped = [r["decision"] for r in steps if r.get("recorded_selected") not in (None, r.get("selected"))]
    if flipped:
        notes.append(f"the critic picked another proposal at decision(s) {flipped[:5]}")
    notes += replayer.notes
    rt = replayer.runtime
    return {"checkpoint": used, "seed": seed, "decisions": len(steps), "holds": len(timeline.holds),
            "execution": rt.execution, "committed_recorded": timeline.has_committed,
            "max_abs_diff": max(diffs, default=0.0), "exact": all(d == 0.0 for d in diffs), "verdict": verdict(diffs),
            "tolerance": ROUNDING_TOLERANCE, "same_kernels": same, "recorded_machine": recorded_machine,
            "machine": here, "first_divergence": first, "notes": notes, "steps": steps}


def verdict(diffs: list[float]) -> str:
    """'exact' | 'matches to float rounding' | 'DIFFERS' for per-decision max |Δ| (see ROUNDING_TOLERANCE)."""
    if all(d == 0.0 for d in diffs):
        return "exact"
    return "matches to float rounding" if max(diffs) <= ROUNDING_TOLERANCE else "DIFFERS"


def rerun_outcome(ep, policy) -> dict | None:
    """Run the episode again closed-loop in simulation (the recorded env seed and policy seed) and compare its
    outcome with the recorded one; None when the bag does not say which task or seed. The re-run follows the
    recorded schedule (which decision's point ran at each tick, holds included: `bags.timeline`), deciding
    through the node's runtime; where the bag does not show it, the recorded strategy and delay run on the
    virtual clock of `preflow eval --inference-delay` (trainer/execution.py). `how` says which."""
    env_seed, policy_seed = ep.episode.get("seed"), ep.policy_seed
    if not ep.env or env_seed is None or policy_seed is None or not ep.outcome.get("complete", ep.complete):
        return None
    timeline = read_timeline(ep)
    replayer = Replayer(ep, policy, int(policy_seed), timeline)
    schedule = executed_schedule(ep, replayer.runtime.dt_ns)
    problem = schedule.problem or _schedule_gap(ep, timeline, schedule, replayer.runtime.dt_ns)
    if problem is None:
        success, length = _follow(ep, replayer, timeline, schedule, int(env_seed))
        how = {"followed": "schedule", "ticks": len(schedule), "hold_ticks": schedule.hold_ticks}
    else:
        success, length, how = _virtual_clock(ep, policy, int(env_seed), int(policy_seed), replayer)
        how["why"] = problem
    recorded = {"success": bool(ep.outcome.get("success")), "length": ep.outcome.get("length")}
    rerun_result = {"success": bool(success), "length": int(length)}
    return {"recorded": recorded, "rerun": rerun_result, "unchanged": recorded == rerun_result, "how": how}


def _schedule_gap(ep, timeline, schedule, dt_ns: int) -> str | None:
    """Why the schedule cannot be followed although every tick's source is known, or None."""
    if timeline.start is None:
        return "the bag has no episode start event (no state to start the schedule from)"
    ticks = [round((t - int(timeline.start["stamp_ns"])) / dt_ns) for t in schedule.stamps_ns]
    if ticks != list(range(len(ticks))):
        return "executed_action misses ticks (the recorder dropped some)"
    if ep.outcome.get("length") is not None and len(ticks) != int(ep.outcome["length"]):
        return f"executed_action covers {len(ticks)} of the episode's {ep.outcome['length']} ticks"
    return None


def _follow(ep, replayer: Replayer, timeline, schedule, env_seed: int) -> tuple[bool, int]:
    """The recorded schedule again: each decision when its tick comes (on the re-run's own state), each hold in
    its place between them, and at every tick the point of the decision the bag says ran then, or the zero
    action; the env stepped as the sim bridge steps it (cast and clipped, trainer/rollout.py)."""
    env = make_env(ep.env)
    obs, _ = env.reset(seed=env_seed)
    pending, chunks = deque(timeline.sent), {}
    zero = hold_chunk(1, replayer.runtime.policy.action_dim)[0]
    success, length = False, 0
    for t, source in zip(schedule.stamps_ns, schedule.sources):
        while pending and pending[0].stamp_ns <= t:  # what the node sent up to this tick, in its order
            sent = pending.popleft()
            answer = replayer.send(sent, obs if sent.stamp_ns == t else None)
            if answer is not None:
                chunks[sent.decision] = answer.sent
        action = zero if source is None else chunks[source[0]][source[1]]
        (step,) = chunk_steps(env, [action], clip=True)
        obs, length, success = step.obs, length + 1, step.success
        if step.done:
            break
    return success, length


def _virtual_clock(ep, policy, env_seed: int, policy_seed: int, replayer: Replayer) -> tuple[bool, int, dict]:
    """The episode under the recorded strategy and delay on trainer/execution.py's virtual clock: lockstep (d = 0)
    unless the bridge's end event says it ran in real time. Motion limits are the node's, not modelled there."""
    rt = replayer.runtime
    realtime = any("hold_ticks" in e for e in ep.events if e.get("event") == "end")
    prefixes = [len(s.committed) for s in replayer.timeline.sent if s.committed is not None]
    delay = 0 if not realtime else (rt.inference_delay if rt.inference_delay >= 0 else
                                    int(np.median(prefixes)) if prefixes else 1)
    cap = ep.outcome.get("length") if ep.outcome.get("reason") == "reset" else None
    run = run_delayed_episode(make_env(ep.env), policy, env_seed, delay, rt.strategy.decides_as, policy_seed, cap)
    return run.success, run.length, {"followed": "virtual clock", "execution": rt.strategy.decides_as,
                                     "inference_delay": delay}


def _outcome_line(o: dict) -> str:
    rec, now, how = o["recorded"], o["rerun"], o["how"]
    if how["followed"] == "schedule":
        followed = f"the recorded schedule, {how['ticks']} ticks of which {how['hold_ticks']} held"
    else:
        followed = f"the virtual clock, {how['execution']} with d = {how['inference_delay']}, as {how['why']}"
    return (f"outcome {'unchanged' if o['unchanged'] else 'CHANGED'}: recorded success {rec['success']} in "
            f"{rec['length']} steps, re-run success {now['success']} in {now['length']} steps ({followed})")


def _rrd_path(out: str, bag: Path, many: bool) -> Path:
    if not many and out.endswith(".rrd"):
        return Path(out)
    name = bag.name.replace(SUFFIX + PARTIAL_SUFFIX, "").replace(SUFFIX, "")
    return Path(out) / f"{name}.rrd"


def _replay_one(path: Path, args, many: bool) -> dict:
    from preflow_ros.bags.raw import read_raw
    from preflow_ros.bags.reader import read_episode
    from preflow_ros.bags.writer import recover_partial

    if args.recover and path.name.endswith(PARTIAL_SUFFIX):
        path = recover_partial(path)
        print(f"recovered -> {path}")
    ep = read_episode(path)
    out = {"bag": str(path), "complete": ep.complete, "episode": ep.episode, "outcome": ep.outcome,
           "topics": {t: {"type": i.type_name, "count": i.count} for t, i in ep.topics.items()}}
    if not args.no_check:
        policy, used = replay_policy(ep, args.checkpoint)
        out["reproduce"] = r = reproduce(ep, seed=args.seed, loaded=(policy, used))
        said = r["verdict"] if r["exact"] else \
            f"{r['verdict']} (max |Δ| {r['max_abs_diff']:.3g}, first at decision {r['first_divergence']})"
        sha = (r["checkpoint"]["sha256"] or "?")[:12]
        note = "" if r["checkpoint"]["matches_recording"] else " (not the recorded checkpoint)"
        holds = f" and {r['holds']} hold{'s' * (r['holds'] > 1)}" if r["holds"] else ""
        print(f"{path.name}: {r['decisions']} chunks{holds} ({r['execution']}): {said}; checkpoint {sha}{note}, "
              f"seed {r['seed']}")
        for line in r["notes"]:
            print(f"  {line}")
        if not args.no_outcome and args.seed is None:
            out["outcome_check"] = o = rerun_outcome(ep, policy)
            if o is not None:
                print(f"  {_outcome_line(o)}")
    if args.rrd:
        from preflow_ros.viz.rerun_viz import export_episode

        out["rerun"] = export_episode(ep, _rrd_path(args.rrd, path, many))
        print(f"{path.name}: Rerun -> {out['rerun']['rrd']}")
    if args.publish:
        from preflow_ros.bags.player import play

        out["publish"] = play(read_raw(path), rate=args.rate, topics=args.topics,
                              wait_for_subscribers_s=args.wait_for_subscribers)
        print(f"{path.name}: published {out['publish']['published']} messages in {out['publish']['wall_s']} s")
    return out


def run(args) -> dict:
    from preflow_ros.bags.reader import episode_files

    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    files = episode_files(args.bag)
    if len(files) == 1:
        episodes = [_replay_one(files[0], args, False)]
    else:  # one damaged bag in a run directory should not hide the others
        episodes = []
        for f in files:
            try:
                episodes.append(_replay_one(f, args, True))
            except BagError as e:
                print(f"{f.name}: skipped: {e}")
                episodes.append({"bag": str(f), "error": str(e)})
    checks = [e["reproduce"] for e in episodes if "reproduce" in e]
    outcomes = [e["outcome_check"] for e in episodes if e.get("outcome_check")]
    return {"bags": len(episodes), "errors": sum("error" in e for e in episodes),
            "all_exact": all(c["exact"] for c in checks) if checks else None,
            "all_within_rounding": all(c["verdict"] != "DIFFERS" for c in checks) if checks else None,
            "outcomes_unchanged": all(o["unchanged"] for o in outcomes) if outcomes else None, "episodes": episodes}
