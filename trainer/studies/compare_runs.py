"""Overlay runs that differ in one setting (e.g. fp32 vs bf16): loss curves in one figure, and a table of
final success (95% Wilson CI), training-loop throughput and wall time.

    python -m trainer.studies.compare_runs runs/precision/fp32 runs/precision/bf16 --out docs/bench/precision

Each run directory is what `preflow train` writes (config.yaml, metrics.csv, eval.csv, summary.json).
Writes `<out>/losses.png` and `<out>/comparison.md`; the label of a run is its directory name.
"""
from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import yaml

from trainer.command_runner import standalone
from trainer.intervals import wilson_interval
from trainer.studies import markdown

CURVES = ("critic/loss", "val/critic_loss", "behavior/loss", "refine/loss", "critic/q_mean", "refine/tau")


def read_csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def load(run: Path) -> dict:
    metrics, evals = read_csv(run / "metrics.csv"), read_csv(run / "eval.csv")
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    config = yaml.safe_load((run / "config.yaml").read_text())
    rates = [float(r["time/steps_per_s"]) for r in metrics if r.get("time/steps_per_s")]
    return {"name": run.name, "metrics": metrics, "evals": evals, "summary": summary, "config": config,
            "steps_per_hour": 3600 * rates[-1] if rates else float("nan")}


def plot_losses(runs: list[dict], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for ax, key in zip(axes.flat, CURVES):
        for run in runs:
            rows = [r for r in run["metrics"] if r.get(key) not in (None, "")]
            ax.plot([int(float(r["step"])) for r in rows], [float(r[key]) for r in rows], label=run["name"], lw=1.2)
        ax.set_title(key)
        ax.set_xlabel("gradient step")
        ax.set_xlim(left=0)
        ax.grid(alpha=0.3)
    axes.flat[0].legend()
    fig.tight_layout()
    path = out / "losses.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def table(runs: list[dict]) -> str:
    rows = []
    for run in runs:
        last = run["evals"][-1]
        episodes = int(run["config"]["eval_episodes"])
        successes = round(float(last["success"]) * episodes)
        lo, hi = wilson_interval(successes, episodes)
        wall = run["summary"].get("wall_time_s", float("nan")) / 60
        rows.append([run["name"], last["step"], f"{float(last['success']):.2f} ({lo:.2f}-{hi:.2f})", episodes,
                     f"{run['steps_per_hour']:.0f}", f"{wall:.1f}"])
    header = ["run", "steps", "final success (95% CI)", "episodes", "gradient steps per hour", "wall time (min)"]
    return "\n".join(markdown.table(header, rows))


def add_arguments(p) -> None:
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--out", required=True)


def compare(runs: list[Path], out: Path) -> dict:
    """The loss overlay and the table of `runs` (run directories), written to `out`."""
    out.mkdir(parents=True, exist_ok=True)
    loaded = [load(Path(r)) for r in runs]
    figure = plot_losses(loaded, out)
    text = table(loaded)
    (out / "comparison.md").write_text(text + f"\n\n![losses]({figure.name})\n")
    print(text)
    return {"figure": str(figure), "table": text}


def run(args) -> dict:
    return compare([Path(r) for r in args.runs], Path(args.out))


main = standalone("trainer.studies.compare_runs")


if __name__ == "__main__":
    sys.exit(main())
