"""Aggregate training runs into the paper's table shapes, with 95% confidence intervals over seeds.

    preflow report runs/sweep1 runs/other_run --out docs/report --json report.json

Reads every run directory below the given paths (a run = `config.yaml` + `eval.csv`). A run's
offline score is its last offline evaluation, its online score its last online evaluation. Per task:
mean over seeds with a t-interval; per domain: the per-seed mean over tasks, then the interval.
Writes `report.md` (tables) and one learning-curve PNG per domain (a marker per evaluation, mean and
95% band over seeds, error bars for a method evaluated once, x from 0).
"""
from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import yaml

from trainer.envs import parse_env_name
from trainer.errors import ConfigError
from trainer.intervals import mean_ci95
from trainer.studies.markdown import table
from trainer.studies.run_cost import training_seconds


@dataclass
class RunResult:
    path: Path
    domain: str
    task: int
    label: str
    seed: int
    offline: float | None
    online: float | None
    wall_time_s: float | None  # training time over all its segments (summary.json); None for an unfinished run
    curve: list[tuple[int, float]]  # (gradient step, success)
    online_start: int | None = None  # gradient step where online fine-tuning began (None: offline only)


def method_label(cfg: dict) -> str:
    """The name a table shows for a run's method: PReFlow (K=8), QAM, QAM-E, FEdit, FEdit (K=8), ...; K where a
    method acts on more than one proposal (FEdit at K > 1 picks among edited chunks, trainer/agents/editor.py)."""
    agent = cfg.get("agent", {})
    method = agent.get("method", "preflow")
    if method == "preflow":
        name = {"flow": "PReFlow", "gaussian": "Gaussian refinement", "none": "no refinement"}[agent["refinement"]]
        return f"{name} (K={agent.get('num_proposals', 1)})"
    if method == "qam":
        return "QAM-E" if agent.get("edit_scale", 0) > 0 else "QAM"
    k = agent.get("num_proposals", 1)
    return f"FEdit (K={k})" if k > 1 else "FEdit"


def load_run(run_dir: Path) -> RunResult | None:
    cfg_path, eval_path = run_dir / "config.yaml", run_dir / "eval.csv"
    if not (cfg_path.exists() and eval_path.exists()):
        return None
    cfg = yaml.safe_load(cfg_path.read_text())
    with open(eval_path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    spec = parse_env_name(cfg["env"])

    def last(phase):
        vals = [float(r["success"]) for r in rows if r.get("phase", "offline") == phase]
        return vals[-1] if vals else None

    curve = [(int(float(r["step"])), float(r["success"])) for r in rows]
    wall = training_seconds(run_dir) if (run_dir / "summary.json").exists() else None
    online_start = int(cfg["steps"]) if cfg.get("online_steps") else None
    return RunResult(run_dir, spec.domain, spec.task, method_label(cfg), int(cfg.get("seed", 0)), last("offline"),
                     last("online"), wall, curve, online_start)


def find_runs(paths: list[str]) -> list[RunResult]:
    runs = []
    for p in paths:
        root = Path(p)
        if not root.exists():
            raise ConfigError(f"no such run directory: {root}")
        for cfg in sorted([root / "config.yaml", *root.rglob("config.yaml")]):
            if cfg.exists() and (r := load_run(cfg.parent)) is not None and r.path not in {x.path for x in runs}:
                runs.append(r)
    return runs


def _cell(values: list[float]) -> str:
    if not values:
        return "–"
    m, hw = mean_ci95(values)
    return f"{100 * m:.1f} ± {100 * hw:.1f} (n={len(values)})" if not math.isnan(hw) else f"{100 * m:.1f} (n=1)"


def tables(runs: list[RunResult]) -> tuple[str, dict]:
    by_task: dict = defaultdict(lambda: {"offline": [], "online": [], "wall_time_s": []})
    per_seed_domain: dict = defaultdict(lambda: defaultdict(lambda: {"offline": [], "online": []}))
    for r in runs:
        for phase in ("offline", "online"):
            v = getattr(r, phase)
            if v is not None:
                by_task[(r.domain, r.task, r.label)][phase].append(v)
                per_seed_domain[(r.domain, r.label)][r.seed][phase].append(v)
        if r.wall_time_s is not None:
            by_task[(r.domain, r.task, r.label)]["wall_time_s"].append(r.wall_time_s)
    data = {"tasks": [], "domains": []}
    task_rows, domain_rows = [], []
    for (domain, task, label), v in sorted(by_task.items()):
        walls = v["wall_time_s"]
        wall = f"{sum(walls) / len(walls) / 60:.1f}" if walls else "–"
        task_rows.append([domain, f"task{task}", label, _cell(v["offline"]), _cell(v["online"]), wall])
        data["tasks"].append({"domain": domain, "task": task, "method": label, **v})
    for (domain, label), seeds in sorted(per_seed_domain.items()):
        agg = {ph: [sum(s[ph]) / len(s[ph]) for s in seeds.values() if s[ph]] for ph in ("offline", "online")}
        domain_rows.append([domain, label, _cell(agg["offline"]), _cell(agg["online"])])
        data["domains"].append({"domain": domain, "method": label, **agg})
    lines = ["## Per task (success %, mean ± 95% CI over seeds)", "",
             *table(["domain", "task", "method", "offline", "online", "wall time per run (min)"], task_rows), "",
             "## Per domain (per-seed mean over tasks, then 95% CI over seeds)", "",
             *table(["domain", "method", "offline", "online"], domain_rows)]
    return "\n".join(lines) + "\n", data


def _curve_stats(runs: list[RunResult]) -> tuple[list[int], list[float], list[float], int]:
    """(steps, mean success %, 95% half-width % (0 where one seed), seeds) of one method on one domain:
    per seed the mean over its tasks at each evaluation step, then the interval over seeds."""
    curves = defaultdict(list)
    for r in runs:
        seed_curve = defaultdict(list)
        for step, s in r.curve:
            seed_curve[step].append(s)
        for step, vals in seed_curve.items():
            curves[step].append(sum(vals) / len(vals))
    steps = sorted(curves)
    stats = [mean_ci95(curves[s]) for s in steps]
    return (steps, [100 * m for m, _ in stats], [0.0 if math.isnan(hw) else 100 * hw for _, hw in stats],
            len({r.seed for r in runs}))


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def curve_figure(runs: list[RunResult], domain: str):
    """One domain's learning curves: every evaluation a marker (a run evaluated once is still a
    visible point), the 95% CI over seeds as a band (as error bars where a method has one
    evaluation), x from 0; the legend lists each drawn method with its seed count."""
    fig, ax = _pyplot().subplots(figsize=(6, 4))
    for label in sorted({r.label for r in runs if r.domain == domain}):
        steps, means, hws, seeds = _curve_stats([r for r in runs if r.domain == domain and r.label == label])
        if not steps:
            continue
        name = f"{label}, {seeds} seed{'s' if seeds != 1 else ''}" + ("" if any(hws) else " (no CI)")
        if len(steps) == 1:
            bars = ax.errorbar(steps, means, yerr=hws, marker="o", markersize=6, capsize=4, linestyle="none",
                               label=name)
            for artist in bars.get_children():
                artist.set_clip_on(False)   # a point on the x = 0 edge stays whole
            continue
        (line,) = ax.plot(steps, means, marker="o", markersize=4, label=name, clip_on=False)
        if any(hws):
            ax.fill_between(steps, [m - h for m, h in zip(means, hws)], [m + h for m, h in zip(means, hws)],
                            alpha=0.18, color=line.get_color(), linewidth=0)
    starts = [r.online_start for r in runs if r.domain == domain and r.online_start is not None]
    if starts:  # updates before this line learned from the offline data alone
        ax.axvline(min(starts), color="0.4", linestyle="--", linewidth=1)
        ax.text(min(starts), 96, "offline  ", ha="right", va="top", fontsize=8, color="0.3")
        ax.text(min(starts), 96, "  online", ha="left", va="top", fontsize=8, color="0.3")
    ax.set_title(f"{domain}: success over training\n(mean over seeds, 95% CI)", fontsize=10)
    ax.set(xlabel="gradient step", ylabel="success (%)", ylim=(-2, 102))
    ax.set_xlim(left=0)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return fig


def learning_curves(runs: list[RunResult], out: Path) -> list[Path]:
    plt = _pyplot()
    paths = []
    for domain in sorted({r.domain for r in runs}):
        fig = curve_figure(runs, domain)
        path = out / f"curve_{domain}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def add_arguments(p) -> None:
    p.add_argument("paths", nargs="+", help="run directories or folders containing them (e.g. a sweep)")
    p.add_argument("--out", default="report", help="where report.md and the curve PNGs go")


def run(args) -> dict:
    runs = find_runs(args.paths)
    if not runs:
        raise ConfigError(f"no runs (config.yaml + eval.csv) under {args.paths}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text, data = tables(runs)
    curves = learning_curves(runs, out)
    (out / "report.md").write_text("# Results\n\n" + text + "\n" +
                                   "\n".join(f"![{p.stem}]({p.name})" for p in curves) + "\n")
    print(text)
    print(f"wrote {out / 'report.md'} and {len(curves)} learning-curve PNGs")
    return {**data, "report": str(out / "report.md"), "curves": [str(p) for p in curves], "runs": len(runs)}


if __name__ == "__main__":  # pragma: no cover
    import argparse
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    print(json.dumps(run(parser.parse_args()), indent=2, default=str))
