"""Replay recorded episode bags: re-check the policy's decisions, re-publish on ROS, export to Rerun.

    preflow replay bags/sample/episode_0000.mcap                 # re-run the recorded checkpoint + seed
    preflow replay bags/sample --checkpoint runs/x/checkpoint    # another checkpoint, every bag in a dir
    preflow replay episode_0000.mcap --publish --rate 2.0        # like `ros2 bag play`, twice as fast
    preflow replay episode_0000.mcap --rrd episode.rrd           # Rerun recording (open: rerun episode.rrd)
    preflow replay episode_0003.mcap.partial --recover           # finalise a crashed episode, then replay it
    preflow replay episode_0000.mcap --seed 7 --json diff.json   # a different seed: chunks must differ

The check reseeds the policy with the episode's seed and calls `decide` on the recorded
observations in order, exactly as the policy node did, and reports per decision the max |Δ|
between its chunk and the recorded one. The verdict is one of
  exact                        every chunk bit-identical (same checkpoint + seed on the same kernels)
  matches to float rounding    max |Δ| <= ROUNDING_TOLERANCE: another CPU's kernels round differently
  DIFFERS                      beyond it: another checkpoint, seed, K or delta, or a flipped selection
The bag records the machine it was served on (trainer/machine.py); replay says whether this one runs
the same kernels, so "not exact" on another CPU is expected and on the same one is a finding. When the
bag names its task and seed, the episode is also run again closed-loop in simulation and its outcome
(success, length) compared with the recorded one.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from preflow_ros.bags.layout import PARTIAL_SUFFIX, SUFFIX, BagError
from preflow_ros.safety import action_before, limits_for
from trainer.execution import TimedChunk
from trainer.machine import describe, machine_info, same_kernels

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


def _replay_policy(ep, checkpoint: str | None):
    """Load the checkpoint to re-run with the node's recorded overrides (K, delta, selection)."""
    from preflow_ros.bags.writer import sha256_file
    from trainer.policy import EMBEDDED_POLICY, Policy

    recorded = ep.run.get("checkpoint", {})
    if checkpoint:
        path = Path(checkpoint)
    elif recorded.get("embedded", not recorded.get("path")):
        path = EMBEDDED_POLICY
    elif Path(recorded["path"]).is_dir():
        path = Path(recorded["path"])
    else:
        raise BagError(f"the recorded checkpoint {recorded['path']} is not on this machine; pass --checkpoint DIR")
    params = ep.run.get("params", {})
    # The recorded proposals say which K the node ran with; the parameter is the fallback.
    recorded_k = int(ep.proposals.shape[1]) if ep.proposals.ndim == 4 and len(ep.proposals) else None
    k = recorded_k or params.get("num_proposals") or None
    delta = params.get("delta")
    policy = Policy.load(path, num_proposals=k, selection=params.get("selection") or None,
                         delta=delta if isinstance(delta, (int, float)) and delta >= 0 else None)
    sha = sha256_file(Path(path) / "model.safetensors") if (Path(path) / "model.safetensors").exists() else ""
    return policy, {"path": str(path), "sha256": sha, "recorded_sha256": recorded.get("sha256"),
                    "matches_recording": bool(sha) and sha == recorded.get("sha256"),
                    "num_proposals": policy.num_proposals}


def _max_diff(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        return float("inf")  # e.g. another K or horizon: nothing to compare element-wise
    return float(np.abs(a - b).max()) if a.size else 0.0


def reproduce(ep, checkpoint: str | None = None, seed: int | None = None, loaded=None) -> dict:
    """Re-run the policy on the recorded observations; per decision, how far its outputs are from the bag's.
    `loaded` is a (policy, checkpoint identity) pair from `_replay_policy`, to reuse one policy."""
    policy, used = loaded or _replay_policy(ep, checkpoint)
    # The node's thread count: a kernel may split its reductions differently with another.
    threads = (ep.run.get("machine") or {}).get("threads") or ep.run.get("params", {}).get("torch_threads")
    if threads:
        torch.set_num_threads(int(threads))
    seed = ep.policy_seed if seed is None else seed
    if seed is None:
        raise BagError(f"{ep.path}: no seed recorded; pass --seed")
    policy.reset(int(seed))
    # The node's motion limits, as recorded: the chunk it sent is the decision bounded against the chunk
    # it sent before (preflow_ros/safety.py; hold chunks are not in the action_chunk topic).
    limits = limits_for(policy, ep.run.get("params", {}))
    dt_ns = round(ep.chunk_dt * 1e9) if ep.chunk_dt else 50_000_000
    steps, previous, decision, sent = [], None, None, None
    for i, (stamp, obs) in enumerate(zip(ep.chunk_stamp_ns, ep.decision_obs())):
        if stamp != previous:  # a repeated observation was answered with the same chunk, no new decision
            decision = policy.decide(obs)
            chunk, _ = limits.apply(decision.chunk, action_before(sent, int(stamp), dt_ns, policy.action_dim))
            sent = TimedChunk(int(stamp), dt_ns, chunk)
        previous = stamp
        row = {"decision": i, "stamp_ns": int(stamp), "chunk_max_abs_diff": _max_diff(chunk, ep.chunks[i]),
               "selected": decision.selected}
        if i < len(ep.proposals):
            row["proposals_max_abs_diff"] = _max_diff(decision.proposals, ep.proposals[i])
            row["q_values_max_abs_diff"] = _max_diff(decision.q_values, ep.q_values[i])
            row["recorded_selected"] = int(ep.selected[i]) if i < len(ep.selected) else None
        steps.append(row)
    diffs = [r["chunk_max_abs_diff"] for r in steps]
    first = next((r["decision"] for r in steps if r["chunk_max_abs_diff"] > 0), None)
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
    flipped = [r["decision"] for r in steps if r.get("recorded_selected") not in (None, r["selected"])]
    if flipped:
        notes.append(f"the critic picked another proposal at decision(s) {flipped[:5]}")
    max_diff = max(diffs, default=0.0)
    return {"checkpoint": used, "seed": int(seed), "decisions": len(steps), "max_abs_diff": max_diff,
            "exact": all(d == 0.0 for d in diffs), "verdict": verdict(diffs), "tolerance": ROUNDING_TOLERANCE,
            "same_kernels": same, "recorded_machine": recorded_machine, "machine": here,
            "first_divergence": first, "notes": notes, "steps": steps}


def verdict(diffs: list[float]) -> str:
    """'exact' | 'matches to float rounding' | 'DIFFERS' for per-decision max |Δ| (see ROUNDING_TOLERANCE)."""
    if all(d == 0.0 for d in diffs):
        return "exact"
    return "matches to float rounding" if max(diffs) <= ROUNDING_TOLERANCE else "DIFFERS"


def rerun_outcome(ep, policy) -> dict | None:
    """Run the episode again closed-loop in simulation (the recorded env seed and policy seed) and compare its
    outcome with the recorded one; None when the bag does not say which task or seed."""
    from trainer.envs import make_env
    from trainer.evaluation import run_episode

    env_seed, policy_seed = ep.episode.get("seed"), ep.policy_seed
    if not ep.env or env_seed is None or policy_seed is None or not ep.outcome.get("complete", ep.complete):
        return None
    # An episode reset before the env ended it is re-run for as long as it was recorded.
    cap = ep.outcome.get("length") if ep.outcome.get("reason") == "reset" else None
    success, length, _ = run_episode(make_env(ep.env), policy, int(env_seed), policy_seed=int(policy_seed),
                                     max_steps=cap)
    recorded = {"success": bool(ep.outcome.get("success")), "length": ep.outcome.get("length")}
    rerun = {"success": bool(success), "length": int(length)}
    return {"recorded": recorded, "rerun": rerun, "unchanged": recorded == rerun}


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
        policy, used = _replay_policy(ep, args.checkpoint)
        out["reproduce"] = r = reproduce(ep, seed=args.seed, loaded=(policy, used))
        said = r["verdict"] if r["exact"] else \
            f"{r['verdict']} (max |Δ| {r['max_abs_diff']:.3g}, first at decision {r['first_divergence']})"
        sha = (r["checkpoint"]["sha256"] or "?")[:12]
        note = "" if r["checkpoint"]["matches_recording"] else " (not the recorded checkpoint)"
        print(f"{path.name}: {r['decisions']} chunks: {said}; checkpoint {sha}{note}, seed {r['seed']}")
        for line in r["notes"]:
            print(f"  {line}")
        if not args.no_outcome and args.seed is None:
            out["outcome_check"] = o = rerun_outcome(ep, policy)
            if o is not None:
                rec, now = o["recorded"], o["rerun"]
                print(f"  outcome {'unchanged' if o['unchanged'] else 'CHANGED'}: recorded success {rec['success']} "
                      f"in {rec['length']} steps, re-run success {now['success']} in {now['length']} steps")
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
