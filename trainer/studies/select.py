"""Choose what ships, on validation seeds only: first the checkpoint, then K and delta on it.

    preflow select --run runs/cs1                       # every snapshot at its own K and delta, then a K x delta grid
    preflow select --run runs/cs1 --episodes 100 --seed 10000 --num-proposals 1,4,8,16 --delta 0,0.05,0.1,0.2 \
        --markdown docs/selection.md --json selection.json

Stage 1 evaluates every `RUN/snapshots/step_*` and `RUN/checkpoint` (`--min-step` skips early ones) at the
policy's own K and delta and picks the highest success (ties: the later step). Stage 2 evaluates that
checkpoint at every K x delta of the grid and picks the best setting that is at least as good as both its
ablations on these same episodes, selection alone (same K, delta 0) and refinement alone (K 1, same delta),
so the shipped setting is chosen to let both mechanisms add; ties go to the smaller K, then the smaller delta.
Every evaluation plays the same seeded episodes (seed + i, trainer/evaluation.py), so rows are paired.
Each one is cached in `RUN/select-eval/` (trainer/studies/eval_cache.py): a rerun, or a selection that was
killed, plays only the evaluations it does not have yet.
The default seeds 10000+ are the training runs' validation seeds; the README's test seeds (0+) are never
used here.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from trainer.checkpoint import load_checkpoint, read_config, resolve_checkpoint, run_checkpoints, save_checkpoint
from trainer.device import CPU, Compute, add_device_argument
from trainer.errors import ConfigError
from trainer.policy import Policy
from trainer.studies.ablate import print_table, settings
from trainer.studies.eval_cache import cached_evaluation
from trainer.studies.markdown import table


def _row(path, episodes: int, seed: int, progress: bool, load, k: int | None = None,
         delta: float | None = None, batch: int = 1, **extra) -> dict:
    """One evaluation, cached in `RUN/select-eval/` beside the checkpoint's run (studies/eval_cache.py)."""
    record = cached_evaluation(select_cache(path), path, episodes, seed, load, k, delta, progress, batch)
    return {**extra, "K": record["K"], "delta": record["delta"], "success": record["success"],
            "ci95": record["ci95"], "mean_length": record["mean_length"]}


def select_cache(checkpoint) -> Path | None:
    """`RUN/select-eval/` for RUN/checkpoint and RUN/snapshots/step_*; None (no cache) for a checkpoint outside
    a run, such as a shipped policy, whose folder must hold the policy and nothing else."""
    path = resolve_checkpoint(checkpoint).resolve()
    if path.parent.name == "snapshots":
        return path.parent.parent / "select-eval"
    return path.parent / "select-eval" if path.name == "checkpoint" else None


def best_checkpoint(run: str, episodes: int, seed: int, min_step: int, progress: bool,
                    compute: Compute = CPU) -> list[dict]:
    rows = []
    for path in run_checkpoints(run, all_snapshots=True):
        step = int(read_config(path)["step"])
        if step >= min_step:
            rows.append(_row(path, episodes, seed, progress, lambda p=path: Policy.load(p, compute.device),
                             batch=compute.batch, step=step, checkpoint=str(path)))
            print(f"step {step}: {rows[-1]['success']:.2f}", flush=True)
    if not rows:
        raise ConfigError(f"no checkpoint of {run} at step >= {min_step}")
    return rows


def grid(checkpoint: str, ks: list[int], deltas: list[float], episodes: int, seed: int,
         progress: bool, compute: Compute = CPU) -> list[dict]:
    base = Policy.load(checkpoint, compute.device)  # loaded once: every row sets its own K and delta on it
    rows = []
    for k in sorted(set(ks) | {1}):
        for delta in sorted(set(deltas) | {0.0}):
            rows.append(_row(checkpoint, episodes, seed, progress, lambda k=k, d=delta: Policy(
                base.agent, base.config, base.device, num_proposals=k, delta=d), k=k, delta=delta,
                batch=compute.batch))
            print(f"K {k} delta {delta:g}: {rows[-1]['success']:.2f}", flush=True)
    return rows


def composing_setting(rows: list[dict]) -> dict | None:
    """The best (K > 1, delta > 0) row that is >= each of its ablations but the behavior flow alone
    (refinement alone and selection alone, `ablate.settings`)."""
    at = {(r["K"], r["delta"]): r["success"] for r in rows}
    ok = [r for r in rows if r["K"] > 1 and r["delta"] > 0
          and all(r["success"] >= at[(k, d)] for _, k, d in settings(r["K"], r["delta"])[1:3])]
    return max(ok, key=lambda r: (r["success"], -r["K"], -r["delta"]), default=None)


def export(chosen: dict, out: str, seed: int, episodes: int, run: str) -> Path:
    """The chosen checkpoint as a policy-only checkpoint whose own K and delta are the chosen ones
    (what `preflow eval`, policy_node and the demo then use by default). Its provenance names the
    checkpoint by run folder name and path inside it, not by this machine's absolute path."""
    agent, config = load_checkpoint(chosen["checkpoint"])
    source = Path(chosen["checkpoint"]).resolve()
    root = Path(run).resolve()
    selected_from = f"{root.name}/{source.relative_to(root)}" if source.is_relative_to(root) else str(source)
    agent.cfg = dataclasses.replace(agent.cfg, num_proposals=chosen["K"], delta=chosen["delta"])
    agent.set_delta(chosen["delta"])
    provenance = {**config.get("provenance", {}), "selected_from": selected_from,
                  "selected_on": {"seed": seed, "episodes": episodes, "validation_success": chosen["success"]}}
    return save_checkpoint(out, agent, config["env"], config["step"], config.get("dataset_id"), provenance=provenance)


def markdown(result: dict) -> str:
    lines = [f"Validation seeds {result['seed']}–{result['seed'] + result['episodes'] - 1} "
             f"({result['episodes']} episodes per row).", "",
             *table(["step", "K", "δ", "success", "95% CI"],
                    ([r["step"], r["K"], f"{r['delta']:g}", f"{r['success']:.2f}",
                      f"{r['ci95'][0]:.2f}–{r['ci95'][1]:.2f}"] for r in result["checkpoints"]))]
    ks = sorted({r["K"] for r in result["grid"]})
    deltas = sorted({r["delta"] for r in result["grid"]})
    at = {(r["K"], r["delta"]): r["success"] for r in result["grid"]}
    lines += ["", f"K × δ at step {result['chosen']['step']}:", "",
              *table(["K \\ δ", *(f"{d:g}" for d in deltas)],
                     ([k, *(f"{at[(k, d)]:.2f}" for d in deltas)] for k in ks))]
    chosen = result["chosen"]
    lines += ["", f"Chosen: step {chosen['step']}, K = {chosen['K']}, δ = {chosen['delta']:g} "
                  f"(validation success {chosen['success']:.2f})."]
    return "\n".join(lines) + "\n"


def add_arguments(p) -> None:
    p.add_argument("--run", required=True, help="a run directory (snapshots/ and checkpoint/)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per evaluation")
    p.add_argument("--seed", type=int, default=10000, help="first validation seed (not the README's test seeds)")
    p.add_argument("--min-step", type=int, default=0, help="skip checkpoints before this gradient step")
    p.add_argument("--checkpoint", default=None, help="skip stage 1 and use this checkpoint for the grid")
    p.add_argument("--num-proposals", "-K", default="1,4,8,16", help="K values of the grid (1 is always added)")
    p.add_argument("--delta", default="0,0.05,0.1,0.2", help="delta values of the grid (0 is always added)")
    p.add_argument("--markdown", default=None, help="write the tables here")
    p.add_argument("--export", default=None, help="write the chosen checkpoint, with the chosen K and delta as its "
                                                  "own, to this directory")
    add_device_argument(p, batch=True)
    p.add_argument("--no-progress", action="store_true")


def run(args) -> dict:
    progress, compute = not args.no_progress, Compute.from_args(args)
    ckpt_rows = ([] if args.checkpoint else
                 best_checkpoint(args.run, args.episodes, args.seed, args.min_step, progress, compute))
    if args.checkpoint:
        policy = Policy.load(args.checkpoint)
        best = {"step": int(policy.config["step"]), "checkpoint": args.checkpoint}
    else:
        best = max(ckpt_rows, key=lambda r: (r["success"], r["step"]))
    rows = grid(best["checkpoint"], [int(k) for k in args.num_proposals.split(",")],
                [float(d) for d in args.delta.split(",")], args.episodes, args.seed, progress, compute)
    composing = composing_setting(rows)
    setting = composing or max(rows, key=lambda r: (r["success"], -r["K"], -r["delta"]))
    result = {"run": args.run, "episodes": args.episodes, "seed": args.seed, "checkpoints": ckpt_rows,
              "grid": rows, "chosen": {"step": best["step"], "checkpoint": best["checkpoint"], "K": setting["K"],
                                       "delta": setting["delta"], "success": setting["success"],
                                       "both_mechanisms_add": composing is not None}}
    if args.export:
        result["exported"] = str(export(result["chosen"], args.export, args.seed, args.episodes, args.run))
    print_table(markdown(result), args.markdown)
    return json.loads(json.dumps(result))
