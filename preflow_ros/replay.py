"""Replay recorded episode bags: re-check the policy's decisions, re-publish on ROS, export to Rerun.

    preflow replay bags/sample/episode_0000.mcap                 # re-run the recorded checkpoint + seed
    preflow replay bags/sample --checkpoint runs/x/checkpoint    # another checkpoint, every bag in a dir
    preflow replay episode_0000.mcap --publish --rate 2.0        # like `ros2 bag play`, twice as fast
    preflow replay episode_0000.mcap --rrd episode.rrd           # Rerun recording (open: rerun episode.rrd)
    preflow replay episode_0003.mcap.partial --recover           # finalise a crashed episode, then replay it
    preflow replay episode_0000.mcap --seed 7 --json diff.json   # a different seed: chunks must differ

The check reseeds the policy with the episode's seed and calls `decide` on the recorded
observations in order, exactly as the policy node did, and reports per decision the max |Δ|
between its chunk and the recorded one. Same checkpoint (sha256) + seed must give 0.0 everywhere.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from preflow_ros.bag_format import PARTIAL_SUFFIX, SUFFIX, BagError

HELP = "re-check, re-publish (like ros2 bag play) or export to Rerun a recorded episode bag"


def add_arguments(p) -> None:
    p.add_argument("bag", help="episode bag (.mcap, .incomplete.mcap, .mcap.partial) or a directory of them")
    p.add_argument("--checkpoint", default=None,
                   help="checkpoint to re-run (default: the one recorded in the bag, else the embedded policy)")
    p.add_argument("--seed", type=int, default=None, help="policy seed (default: the episode's recorded seed)")
    p.add_argument("--no-check", action="store_true", help="skip re-running the policy")
    p.add_argument("--publish", action="store_true", help="re-publish the bag's topics with the recorded timing")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor for --publish")
    p.add_argument("--topics", nargs="+", default=None, help="only publish these topics")
    p.add_argument("--wait-for-subscribers", type=float, default=2.0, metavar="S",
                   help="--publish: wait up to S seconds for subscribers before starting")
    p.add_argument("--rrd", default=None, help="write a Rerun .rrd (a directory when replaying several bags)")
    p.add_argument("--recover", action="store_true",
                   help="turn a crashed .mcap.partial into a valid .incomplete.mcap before replaying it")
    p.add_argument("--json", default=None, help="write the report here")


def _replay_policy(ep, checkpoint: str | None):
    """Load the checkpoint to re-run with the node's recorded overrides (K, delta, selection)."""
    from preflow_ros.bag_writer import sha256_file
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


def reproduce(ep, checkpoint: str | None = None, seed: int | None = None) -> dict:
    """Re-run the policy on the recorded observations; per decision, how far its outputs are from the bag's."""
    policy, used = _replay_policy(ep, checkpoint)
    seed = ep.policy_seed if seed is None else seed
    if seed is None:
        raise BagError(f"{ep.path}: no seed recorded; pass --seed")
    policy.reset(int(seed))
    steps, previous, decision = [], None, None
    for i, (stamp, obs) in enumerate(zip(ep.chunk_stamp_ns, ep.decision_obs())):
        if stamp != previous:  # a repeated observation was answered with the same chunk, no new decision
            decision = policy.decide(obs)
        previous = stamp
        row = {"decision": i, "stamp_ns": int(stamp), "chunk_max_abs_diff": _max_diff(decision.chunk, ep.chunks[i]),
               "selected": decision.selected}
        if i < len(ep.proposals):
            row["proposals_max_abs_diff"] = _max_diff(decision.proposals, ep.proposals[i])
            row["q_values_max_abs_diff"] = _max_diff(decision.q_values, ep.q_values[i])
            row["recorded_selected"] = int(ep.selected[i]) if i < len(ep.selected) else None
        steps.append(row)
    diffs = [r["chunk_max_abs_diff"] for r in steps]
    first = next((r["decision"] for r in steps if r["chunk_max_abs_diff"] > 0), None)
    notes = []
    device = str(ep.run.get("params", {}).get("device", "cpu"))
    if not device.startswith("cpu"):  # GPU kernels round differently: low-bit differences are expected
        notes.append(f"recorded on {device}, re-run on cpu: bit-exact agreement is not expected")
    if not used["matches_recording"]:
        notes.append("the checkpoint re-run is not the recorded one (sha256 differs)")
    return {"checkpoint": used, "seed": int(seed), "decisions": len(steps),
            "max_abs_diff": max(diffs, default=0.0), "exact": all(d == 0.0 for d in diffs),
            "first_divergence": first, "notes": notes, "steps": steps}


def _rrd_path(out: str, bag: Path, many: bool) -> Path:
    if not many and out.endswith(".rrd"):
        return Path(out)
    name = bag.name.replace(SUFFIX + PARTIAL_SUFFIX, "").replace(SUFFIX, "")
    return Path(out) / f"{name}.rrd"


def _replay_one(path: Path, args, many: bool) -> dict:
    from preflow_ros.bag_raw import read_raw
    from preflow_ros.bag_reader import read_episode
    from preflow_ros.bag_writer import recover_partial

    if args.recover and path.name.endswith(PARTIAL_SUFFIX):
        path = recover_partial(path)
        print(f"recovered -> {path}")
    ep = read_episode(path)
    out = {"bag": str(path), "complete": ep.complete, "episode": ep.episode, "outcome": ep.outcome,
           "topics": {t: {"type": i.type_name, "count": i.count} for t, i in ep.topics.items()}}
    if not args.no_check:
        out["reproduce"] = r = reproduce(ep, args.checkpoint, args.seed)
        verdict = "reproduced exactly" if r["exact"] else \
            f"DIFFER (max |Δ| {r['max_abs_diff']:.3g}, first at decision {r['first_divergence']})"
        sha = (r["checkpoint"]["sha256"] or "?")[:12]
        note = "" if r["checkpoint"]["matches_recording"] else " (not the recorded checkpoint)"
        print(f"{path.name}: {r['decisions']} chunks {verdict}; checkpoint {sha}{note}, seed {r['seed']}")
    if args.rrd:
        from preflow_ros.rerun_viz import export_episode

        out["rerun"] = export_episode(ep, _rrd_path(args.rrd, path, many))
        print(f"{path.name}: Rerun -> {out['rerun']['rrd']}")
    if args.publish:
        from preflow_ros.bag_player import play

        out["publish"] = play(read_raw(path), rate=args.rate, topics=args.topics,
                              wait_for_subscribers_s=args.wait_for_subscribers)
        print(f"{path.name}: published {out['publish']['published']} messages in {out['publish']['wall_s']} s")
    return out


def run(args) -> dict:
    import torch

    from preflow_ros.bag_reader import episode_files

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
    return {"bags": len(episodes), "errors": sum("error" in e for e in episodes),
            "all_exact": all(c["exact"] for c in checks) if checks else None, "episodes": episodes}
