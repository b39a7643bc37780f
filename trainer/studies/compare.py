"""Methods against each other at equal budget: every trial of a sweep at the end of offline and at the end of
online, on the same test episodes, with paired differences, in the paper's table form (offline -> online).

    preflow compare ~/preflow-runs/cube-double --episodes 100 --seed 0 --out docs/results/cube-double/comparison

A trial is a run directory (`preflow train`'s, e.g. one cell of `preflow sweep`). Its offline end is the
snapshot at the last offline step (`snapshots/step_<steps>`); its online end is the final checkpoint of a
finished run (`summary.json`). A trial still training is shown with what it has: its offline result when that
snapshot exists, its validation curve so far, and how far it is.

Every checkpoint plays the same seeded test episodes (episode i resets the env with seed + i,
trainer/evaluation.py), so two methods' results are paired episode by episode: "PReFlow - X" is the mean
over episodes of (PReFlow's success - X's success), each method averaged over its training seeds first, with
a 95% normal interval over episodes. Each rate has a 95% Wilson interval over its episodes; a method with
several seeds also gets the mean over seeds. Evaluations are cached in `RUN/test-eval/`
(trainer/studies/eval_cache.py), so rerunning the command as trials finish plays only the new checkpoints.

"Env steps to 0.9" reads the training run's own validation evaluations (`eval.csv`: validation seeds, never
the test seeds): the first online evaluation at or above 0.9 success.

Writes `<out>/comparison.md` (tables), `<out>/online_curves.png` (validation success against online env
steps, one line per trial) and `<out>/curves.csv` (the same curves as numbers). All trials must share one task
and budget. (`python -m trainer.studies.compare_runs` is the other tool: it overlays runs' loss curves.)
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from trainer.checkpoint import read_config
from trainer.device import CPU, Compute, add_device_argument
from trainer.errors import ConfigError
from trainer.intervals import mean_ci95, paired_difference
from trainer.policy import Policy
from trainer.studies.compare_runs import read_csv
from trainer.studies.eval_cache import cached_evaluation
from trainer.studies.markdown import table
from trainer.studies.report import method_label

REFERENCE = "PReFlow"  # the method every other one is compared with, by the start of its label
THRESHOLD = 0.9


@dataclass
class Trial:
    path: Path
    env: str
    method: str
    seed: int
    offline_steps: int
    online_steps: int
    curve: list[dict]  # eval.csv rows: step, phase, env_steps, success
    finished: bool
    offline: dict | None = None  # cached_evaluation records
    online: dict | None = None
    progress: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.method}, seed {self.seed}"

    def env_steps_to(self, threshold: float) -> int | None:
        hits = [int(float(r["env_steps"])) for r in self.curve
                if r["phase"] == "online" and float(r["success"]) >= threshold]
        return min(hits) if hits else None


def load_trial(run: Path) -> Trial:
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    curve = read_csv(run / "eval.csv") if (run / "eval.csv").exists() else []
    trial = Trial(run, cfg["env"], method_label(cfg), int(cfg.get("seed", 0)), int(cfg["steps"]),
                  int(cfg.get("online_steps", 0)), curve, (run / "summary.json").exists())
    ckpt = run / "checkpoint"
    if (ckpt / "config.json").exists():
        meta = ckpt / "train_state.json"
        state = json.loads(meta.read_text()) if meta.exists() else {}
        trial.progress = {"step": int(read_config(ckpt)["step"]), "env_steps": int(state.get("env_steps", 0))}
    return trial


def offline_end(trial: Trial) -> Path | None:
    snap = trial.path / "snapshots" / f"step_{trial.offline_steps:07d}"
    if (snap / "config.json").exists():
        return snap
    ckpt = trial.path / "checkpoint"
    done_offline_only = trial.finished and trial.online_steps == 0
    return ckpt if done_offline_only and (ckpt / "config.json").exists() else None


def online_end(trial: Trial) -> Path | None:
    return trial.path / "checkpoint" if trial.finished and trial.online_steps > 0 else None


def evaluate_trials(trials: list[Trial], episodes: int, seed: int, progress: bool, compute: Compute = CPU) -> None:
    for trial in trials:
        for phase, path in (("offline", offline_end(trial)), ("online", online_end(trial))):
            if path is not None:
                record = cached_evaluation(trial.path / "test-eval", path, episodes, seed,
                                           lambda p=path: Policy.load(p, compute.device), progress=progress,
                                           batch=compute.batch)
                # pairing by episode needs every record on the same episodes (the cache key holds both)
                assert (record["seed"], record["episodes"]) == (seed, episodes), record
                setattr(trial, phase, record)
                print(f"{trial.name}, {phase} end (step {record['step']}): {record['success']:.2f}", flush=True)


def _rate(record: dict | None) -> str:
    if record is None:
        return "–"
    return f"{100 * record['success']:.0f} [{100 * record['ci95'][0]:.0f}, {100 * record['ci95'][1]:.0f}]"


def _method_mean(records: list[dict]) -> str:
    """One method over the seeds measured at this end: the mean success %, with the t-interval over seeds when
    there are several, else the single trial's Wilson interval. n says how many, as a trial may not be there yet."""
    if not records:
        return "–"
    if len(records) == 1:
        return f"{_rate(records[0])} (n=1)"
    mean, half = mean_ci95([r["success"] for r in records])
    return f"{100 * mean:.1f} ± {100 * half:.1f} (n={len(records)})"


def _per_episode_mean(records: list[dict]) -> list[float]:
    return [sum(ep) / len(ep) for ep in zip(*(r["successes"] for r in records), strict=True)]


def methods(trials: list[Trial]) -> list[str]:
    """Method labels, the reference first."""
    return sorted({t.method for t in trials}, key=lambda m: (not m.startswith(REFERENCE), m))


def paired_differences(trials: list[Trial], phase: str) -> list[dict]:
    """The reference minus each other method at one end, over the episodes both played."""
    by_method = {m: [getattr(t, phase) for t in trials if t.method == m and getattr(t, phase)] for m in methods(trials)}
    ref = next((m for m in by_method if m.startswith(REFERENCE)), None)
    if ref is None or not by_method[ref]:
        return []
    rows = []
    for other, records in by_method.items():
        if other == ref or not records:
            continue
        mean, low, high = paired_difference(_per_episode_mean(by_method[ref]), _per_episode_mean(records))
        rows.append({"phase": phase, "reference": ref, "other": other, "mean": mean, "low": low, "high": high,
                     "episodes": len(records[0]["successes"]), "seeds": [len(by_method[ref]), len(records)]})
    return rows


def _trial_status(trial: Trial) -> str:
    if trial.finished:
        return "finished"
    p = trial.progress
    if not p:
        return "not started"
    if p["step"] < trial.offline_steps:
        return f"offline, step {p['step']:,} of {trial.offline_steps:,}"
    return f"online, env step {p['env_steps']:,} of {trial.online_steps:,}"


def markdown(trials: list[Trial], episodes: int, seed: int) -> str:
    seeds = f"test seeds {seed}–{seed + episodes - 1}"
    lines = [f"Success % on {episodes} test episodes ({seeds}), [95% Wilson CI]; several seeds: mean ± 95% "
             "t-interval over seeds.", "",
             *table(["method", "trials", "offline", "→ online", "env steps to 0.9 validation (per seed)"],
                    (_method_row(m, [t for t in trials if t.method == m]) for m in methods(trials))), ""]
    lines += table(["trial", "status", "offline (step)", "online (step)", "env steps to 0.9"],
                   ([t.name, _trial_status(t), _end_text(t.offline), _end_text(t.online), _reach(t)]
                    for t in sorted(trials, key=lambda t: (methods(trials).index(t.method), t.seed))))
    diffs = paired_differences(trials, "offline") + paired_differences(trials, "online")
    if diffs:
        lines += ["", "Paired by test episode (each method averaged over its seeds first):", "",
                  *table(["end", "difference", "seeds", "points", "95% CI"],
                         ([d["phase"], f"{d['reference']} − {d['other']}", f"{d['seeds'][0]} vs {d['seeds'][1]}",
                           f"{100 * d['mean']:+.0f}", f"[{100 * d['low']:+.0f}, {100 * d['high']:+.0f}]"]
                          for d in diffs))]
    return "\n".join(lines) + "\n"


def _method_row(method: str, group: list[Trial]) -> list[str]:
    return [method, str(len(group)), _method_mean([t.offline for t in group if t.offline]),
            _method_mean([t.online for t in group if t.online]), ", ".join(_reach(t) for t in group)]


def _end_text(end: dict | None) -> str:
    return f"{_rate(end)} ({end['step']:,})" if end else "–"


def _reach(trial: Trial) -> str:
    hit = trial.env_steps_to(THRESHOLD)
    if hit is not None:
        return f"{hit:,}"
    online = [r for r in trial.curve if r["phase"] == "online"]
    if not online:
        return "–"
    last = int(float(online[-1]["env_steps"]))
    return f"not by {last:,}" + ("" if trial.finished else " (running)")


def write_curves(trials: list[Trial], out: Path) -> Path:
    path = out / "curves.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trial", "method", "seed", "phase", "step", "env_steps", "success", "ci_low", "ci_high"])
        for t in trials:
            for r in t.curve:
                w.writerow([t.path.name, t.method, t.seed, r["phase"], r["step"], r["env_steps"], r["success"],
                            r["ci_low"], r["ci_high"]])
    return path


def plot_online(trials: list[Trial], out: Path) -> Path:
    """Validation success against online env steps; env step 0 is the last offline evaluation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    colours = {m: f"C{i}" for i, m in enumerate(methods(trials))}
    styles = ["-", "--", ":", "-."]
    for t in trials:
        online = [(int(float(r["env_steps"])), float(r["success"])) for r in t.curve if r["phase"] == "online"]
        if not online:  # still offline: its latest offline evaluation is not yet the end of offline
            continue
        offline = [r for r in t.curve if r["phase"] == "offline"]
        points = ([(0, float(offline[-1]["success"]))] if offline else []) + online
        ax.plot(*zip(*points), marker="o", markersize=3, color=colours[t.method],
                linestyle=styles[t.seed % len(styles)], label=t.name, clip_on=False)
    ax.axhline(THRESHOLD, color="0.6", linewidth=0.8, linestyle=":")
    ax.set(xlabel="online env steps", ylabel="validation success", ylim=(-0.02, 1.02))
    ax.set_xlim(left=0)
    ax.set_title("Online fine-tuning (validation episodes; step 0 = end of offline)", fontsize=10)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    path = out / "online_curves.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run_directories(paths: list[Path]) -> list[Path]:
    """Each path as a run directory (it has config.yaml), or the run directories one level below it (a sweep)."""
    dirs = []
    for root in paths:
        if not root.exists():
            raise ConfigError(f"no such directory: {root}")
        dirs += [root] if (root / "config.yaml").exists() else sorted(p.parent for p in root.glob("*/config.yaml"))
    if not dirs:
        raise ConfigError(f"no run directories (with config.yaml) in {', '.join(map(str, paths))}")
    return dirs


def find_trials(paths: list[Path]) -> list[Trial]:
    trials = [load_trial(d) for d in run_directories(paths)]
    budgets = {(t.env, t.offline_steps, t.online_steps) for t in trials}
    if len(budgets) > 1:  # a comparison is one task at one budget: anything else pairs unlike episodes
        raise ConfigError("these runs differ in task or budget (env, offline steps, online env steps): "
                          + "; ".join(f"{e} {a}/{b}" for e, a, b in sorted(budgets)) + "; compare one at a time")
    return trials


def compare(paths: list[Path], out: Path, episodes: int = 100, seed: int = 0, progress: bool = True,
            compute: Compute = CPU) -> dict:
    if episodes < 1:
        raise ConfigError(f"--episodes must be at least 1, got {episodes}")
    trials = find_trials(paths)
    evaluate_trials(trials, episodes, seed, progress, compute)
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(trials, episodes, seed)
    figure, curves = plot_online(trials, out), write_curves(trials, out)
    (out / "comparison.md").write_text(text + f"\n![online curves]({figure.name})\n\nCurves as numbers: "
                                              f"[`{curves.name}`]({curves.name}).\n")
    print(text)
    return {"episodes": episodes, "seed": seed, "figure": str(figure), "curves": str(curves),
            "trials": [{"run": str(t.path), "method": t.method, "seed": t.seed, "status": _trial_status(t),
                        "offline": _summary(t.offline), "online": _summary(t.online),
                        "env_steps_to_0.9": t.env_steps_to(THRESHOLD)} for t in trials],
            "paired_differences": paired_differences(trials, "offline") + paired_differences(trials, "online")}


def _summary(record: dict | None) -> dict | None:
    return None if record is None else {k: record[k] for k in ("step", "success", "ci95", "mean_length", "successes")}


def add_arguments(p) -> None:
    p.add_argument("paths", nargs="+", help="a sweep directory (one run directory per trial) or run directories")
    p.add_argument("--episodes", type=int, default=100, help="test episodes per checkpoint")
    p.add_argument("--seed", type=int, default=0, help="first test seed (validation seeds are 10000+)")
    p.add_argument("--out", required=True, help="where comparison.md, online_curves.png and curves.csv go")
    add_device_argument(p, batch=True)
    p.add_argument("--no-progress", action="store_true")


def run(args) -> dict:
    return compare([Path(p).expanduser() for p in args.paths], Path(args.out), args.episodes, args.seed,
                   not args.no_progress, Compute.from_args(args))
