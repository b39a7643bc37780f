"""Which mechanism earns the success: the behavior flow alone, refinement alone, selection alone, and both.

    preflow ablate                                     # the embedded policy at its own K and delta, 100 episodes
    preflow ablate --checkpoint runs/cs1/checkpoint --num-proposals 8 --delta 0.1 --episodes 100 --seed 4242 \
        --markdown docs/ablation.md --json ablation.json
    preflow ablate --checkpoint runs/cs1 --all-snapshots --min-step 40000 -K 4 --delta 0.1   # over training

Every row evaluates the same checkpoint on the same seeded episodes (trainer/evaluation.py: episode i resets
the env and the policy's noise with seed + i), so the rows differ only in (K, delta) and their differences are
paired. Each rate has a 95% Wilson interval; each difference "both - X" has a 95% interval from the paired
per-episode differences (normal approximation; exact pairing is why it is much narrower than the two rates'
intervals together). `--all-snapshots` repeats the four rows on every snapshot of a run and writes
ablation.csv and ablation.png (success of each row against the gradient step) into --out.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

from trainer.checkpoint import SHIPPED_POLICIES, read_config, resolve_checkpoint, run_checkpoints
from trainer.device import CPU, Compute, add_device_argument
from trainer.errors import ConfigError
from trainer.evaluation import evaluate
from trainer.intervals import paired_difference
from trainer.policy import Policy
from trainer.studies.markdown import table

EMBEDDED_POLICY_NAME = next(iter(SHIPPED_POLICIES))



def settings(k: int, delta: float, refinement: str = "refinement") -> list[tuple[str, int, float]]:
    """(what the row isolates, K, delta) in the order of the README's table. `refinement` names what delta
    bounds: PReFlow's refinement, or FEdit's edit (trainer/agents/editor.py)."""
    return [("behavior flow alone", 1, 0.0), (f"{refinement} alone", 1, delta), ("selection alone", k, 0.0),
            (f"selection + {refinement} (shipped)", k, delta)]


def run_ablation(checkpoint, episodes: int, seed: int, k: int | None, delta: float | None, progress: bool,
                 also: list[tuple[int, float]] = (), compute: Compute = CPU) -> dict:
    base = Policy.load(checkpoint, compute.device)  # loaded once: each row sets its own K and delta on it
    k = k or base.num_proposals
    delta = base.delta if delta is None else delta
    rows = []
    main = settings(k, delta, base.agent.delta_bounds)
    extra = [("another setting", ak, ad) for ak, ad in also if (ak, ad) not in {(r[1], r[2]) for r in main}]
    for label, row_k, row_delta in main[:-1] + extra + main[-1:]:  # the shipped setting last
        policy = Policy(base.agent, base.config, base.device, num_proposals=row_k, delta=row_delta)
        result = evaluate(policy, episodes=episodes, seed=seed, progress=progress, batch=compute.batch)
        rows.append({"isolates": label, "K": row_k, "delta": row_delta, "success": result.success_rate,
                     "ci95": list(result.success_ci95), "successes": result.successes})
    both = rows[-1]["successes"]
    comparisons = {f"shipped - {r['isolates']}": dict(zip(("mean", "low", "high"),
                                                          paired_difference(both, r["successes"])))
                   for r in rows[:-1] if r["isolates"] != "another setting"}
    return {"checkpoint": str(checkpoint), "step": int(base.config["step"]), "env": base.env, "episodes": episodes,
            "seed": seed, "K": k,
            "delta": delta, "rows": rows, "paired_differences": comparisons}


def markdown_table(result: dict) -> str:
    also = ",".join(f"{r['K']}:{r['delta']:g}" for r in result["rows"] if r["isolates"] == "another setting")
    lines = [f"`preflow ablate --checkpoint {result['checkpoint']} --num-proposals {result['K']} --delta "
             f"{result['delta']:g} --episodes {result['episodes']} --seed {result['seed']}"
             f"{f' --also {also}' if also else ''}` ({result['env']})", "",
             *table(["K", "δ", "success", "95% CI", "what it isolates"],
                    ([r["K"], f"{r['delta']:g}", f"{r['success']:.2f}", f"{r['ci95'][0]:.2f}–{r['ci95'][1]:.2f}",
                      r["isolates"]] for r in result["rows"])), ""]
    lines += table(["paired difference", "mean", "95% CI"],
                   ([name, f"{d['mean']:+.2f}", f"{d['low']:+.2f} to {d['high']:+.2f}"]
                    for name, d in result["paired_differences"].items()))
    return "\n".join(lines) + "\n"


def print_table(table: str, path: str | None) -> None:
    """Print a markdown table and, with --markdown PATH, write it there too (shared with `preflow select`)."""
    print(table)
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(table)


CURVE_FIELDS = ("step", "isolates", "K", "delta", "success", "ci_low", "ci_high")


def write_curve(results: list[dict], out: Path) -> tuple[Path, Path]:
    """ablation.csv (a row per checkpoint and setting) and ablation.png (each setting's success, 95% band)."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    rows = [{"step": res["step"], **{k: r[k] for k in ("isolates", "K", "delta", "success")},
             "ci_low": r["ci95"][0], "ci_high": r["ci95"][1]} for res in results for r in res["rows"]]
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "ablation.csv", "w", newline="") as f:
        w = csv.DictWriter(f, CURVE_FIELDS)
        w.writeheader()
        w.writerows(rows)
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for label in dict.fromkeys(r["isolates"] for r in rows):
        mine = sorted((r for r in rows if r["isolates"] == label), key=lambda r: r["step"])
        k, d = mine[0]["K"], mine[0]["delta"]
        steps = [r["step"] for r in mine]
        (line,) = ax.plot(steps, [100 * r["success"] for r in mine], "o-", ms=4, label=f"{label} (K={k}, δ={d:g})")
        ax.fill_between(steps, [100 * r["ci_low"] for r in mine], [100 * r["ci_high"] for r in mine],
                        color=line.get_color(), alpha=0.12, linewidth=0)
    ax.set(xlabel="gradient step", ylabel="success (%)", ylim=(-2, 102),
           title=f"{results[0]['env']}: {results[0]['episodes']} episodes per point, seeds {results[0]['seed']}+")
    ax.title.set_fontsize(9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "ablation.png", dpi=110)
    plt.close(fig)
    return out / "ablation.csv", out / "ablation.png"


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
    p.add_argument("--all-snapshots", action="store_true", help="--checkpoint is a run: the four rows on every "
                                                                "snapshot, to ablation.csv and ablation.png in --out")
    p.add_argument("--min-step", type=int, default=0, help="with --all-snapshots: skip snapshots before this step")
    p.add_argument("--out", default=None, help="with --all-snapshots: where the CSV and plot go (default RUN/ablation)")
    add_device_argument(p, batch=True)
    p.add_argument("--no-progress", action="store_true")


def run_over_training(args) -> dict:
    paths = [p for p in run_checkpoints(args.checkpoint, all_snapshots=True) if read_config(p)["step"] >= args.min_step]
    results = []
    for path in paths:
        results.append(run_ablation(path, args.episodes, args.seed, args.num_proposals, args.delta,
                                    not args.no_progress, compute=Compute.from_args(args)))
        print(f"step {results[-1]['step']}: " + ", ".join(f"{r['isolates']} {r['success']:.2f}"
                                                            for r in results[-1]["rows"]), flush=True)
    out = Path(args.out) if args.out else resolve_checkpoint(args.checkpoint) / "ablation"
    csv_path, png = write_curve(results, out)
    print(f"wrote {csv_path} and {png}")
    return {"csv": str(csv_path), "plot": str(png), "checkpoints": results}


def run(args) -> dict:
    if args.all_snapshots:
        if not args.checkpoint:
            raise ConfigError("--all-snapshots needs --checkpoint RUN (a run directory with snapshots/)")
        return run_over_training(args)
    also = [(int(k), float(d)) for k, d in (item.split(":") for item in args.also.split(",") if item)]
    result = run_ablation(args.checkpoint or EMBEDDED_POLICY_NAME, args.episodes, args.seed, args.num_proposals,
                          args.delta, not args.no_progress, also, Compute.from_args(args))
    print_table(markdown_table(result), args.markdown)
    return json.loads(json.dumps(result))
