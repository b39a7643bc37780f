"""Which mechanism earns the success: the behavior flow alone, refinement alone, selection alone, and both.

    preflow ablate                                     # the embedded policy at its own K and delta, 100 episodes
    preflow ablate --checkpoint runs/cs1/checkpoint --num-proposals 8 --delta 0.1 --episodes 100 --seed 4242 \
        --markdown docs/ablation.md --json ablation.json

Every row evaluates the same checkpoint on the same seeded episodes (trainer/evaluation.py: episode i resets
the env and the policy's noise with seed + i), so the rows differ only in (K, delta) and their differences are
paired. Each rate has a 95% Wilson interval; each difference "both - X" has a 95% interval from the paired
per-episode differences (normal approximation; exact pairing is why it is much narrower than the two rates'
intervals together).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from trainer.evaluation import evaluate
from trainer.checkpoint import SHIPPED_POLICIES
from trainer.policy import Policy

EMBEDDED_POLICY_NAME = next(iter(SHIPPED_POLICIES))

HELP = "ablation of selection and refinement on one checkpoint: K=1/delta=0, K=1/delta, K/delta=0, K/delta"


def settings(k: int, delta: float) -> list[tuple[str, int, float]]:
    """(what the row isolates, K, delta) in the order of the README's table."""
    return [("behavior flow alone", 1, 0.0), ("refinement alone", 1, delta), ("selection alone", k, 0.0),
            ("selection + refinement (shipped)", k, delta)]


def paired_difference(a: list[int], b: list[int], z: float = 1.96) -> tuple[float, float, float]:
    """Mean of a_i - b_i over paired episodes and its 95% interval (normal approximation)."""
    d = [x - y for x, y in zip(a, b, strict=True)]
    mean = sum(d) / len(d)
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / max(len(d) - 1, 1))
    half = z * sd / math.sqrt(len(d))
    return mean, max(mean - half, -1.0), min(mean + half, 1.0)


def run_ablation(checkpoint, episodes: int, seed: int, k: int | None, delta: float | None, progress: bool,
                 also: list[tuple[int, float]] = ()) -> dict:
    base = Policy.load(checkpoint)   # loaded once: each row sets its own K and delta on the same agent
    k = k or base.num_proposals
    delta = round(float(base.agent.delta), 6) if delta is None else delta  # a float32 buffer
    rows = []
    main = settings(k, delta)
    extra = [("another setting", ak, ad) for ak, ad in also if (ak, ad) not in {(r[1], r[2]) for r in main}]
    for label, row_k, row_delta in main[:-1] + extra + main[-1:]:  # the shipped setting last
        policy = Policy(base.agent, base.config, num_proposals=row_k, delta=row_delta)
        result = evaluate(policy, episodes=episodes, seed=seed, progress=progress)
        rows.append({"isolates": label, "K": row_k, "delta": row_delta, "success": result.success_rate,
                     "ci95": list(result.success_ci95), "successes": result.successes})
    both = rows[-1]["successes"]
    comparisons = {f"shipped - {r['isolates']}": dict(zip(("mean", "low", "high"),
                                                          paired_difference(both, r["successes"])))
                   for r in rows[:-1] if r["isolates"] != "another setting"}
    return {"checkpoint": str(checkpoint), "env": base.env, "episodes": episodes, "seed": seed, "K": k,
            "delta": delta, "rows": rows, "paired_differences": comparisons}


def markdown_table(result: dict) -> str:
    also = ",".join(f"{r['K']}:{r['delta']:g}" for r in result["rows"] if r["isolates"] == "another setting")
    lines = [f"`preflow ablate --checkpoint {result['checkpoint']} --num-proposals {result['K']} --delta "
             f"{result['delta']:g} --episodes {result['episodes']} --seed {result['seed']}"
             f"{f' --also {also}' if also else ''}` ({result['env']})", "",
             "| K | δ | success | 95% CI | what it isolates |", "|---|---|---|---|---|"]
    lines += [f"| {r['K']} | {r['delta']:g} | {r['success']:.2f} | {r['ci95'][0]:.2f}–{r['ci95'][1]:.2f} | "
              f"{r['isolates']} |" for r in result["rows"]]
    lines += ["", "| paired difference | mean | 95% CI |", "|---|---|---|"]
    lines += [f"| {name} | {d['mean']:+.2f} | {d['low']:+.2f} to {d['high']:+.2f} |"
              for name, d in result["paired_differences"].items()]
    return "\n".join(lines) + "\n"


def add_arguments(p) -> None:
    p.add_argument("--checkpoint", default=None, help="shipped policy name or checkpoint dir (default: embedded)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="first episode seed (the README's test seeds start at 0)")
    p.add_argument("--num-proposals", "-K", type=int, default=None, help="K of the selection rows (default: "
                                                                           "the checkpoint's)")
    p.add_argument("--delta", type=float, default=None, help="delta of the refinement rows (default: the "
                                                             "checkpoint's)")
    p.add_argument("--also", default="", help="more K:delta rows for the table, e.g. 8:0,32:0,8:0.05 (no paired "
                                              "difference is computed for them)")
    p.add_argument("--markdown", default=None, help="write the table here")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", help="write the result here")


def run(args) -> dict:
    also = [(int(k), float(d)) for k, d in (item.split(":") for item in args.also.split(",") if item)]
    result = run_ablation(args.checkpoint or EMBEDDED_POLICY_NAME, args.episodes, args.seed, args.num_proposals,
                          args.delta, not args.no_progress, also)
    table = markdown_table(result)
    print(table)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(table)
    return json.loads(json.dumps(result))
