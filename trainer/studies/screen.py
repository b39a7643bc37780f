"""Which configuration of each method goes online? Offline screening runs read from their validation curves.

    preflow screen ~/preflow-runs/cube-double-screen --last 2 --out docs/results/cube-double/screen

A screening trial is an offline-only run (a cell of `preflow sweep`) evaluated every `eval_interval` steps on
validation seeds (10000+, trainer/train.py): no test seed is played here. Each trial is scored by the mean of its
last `--last` validation evaluations (one evaluation of 20 episodes is noisy; the mean of the end of the curve is
what the run has learned, not a lucky draw), and the best-scoring trial of each method is chosen. A trial still
training is listed with its curve so far and is not chosen until it reaches its last offline step. The knobs that
differ between trials are read from their resolved config.yaml, so the table says what each trial changed.

With `--episodes N` each finished trial is scored instead on N validation episodes of its own, played from its
offline end (the same episodes for every trial, so the scores are paired): the decision that sends one
configuration online then rests on N episodes, not on the 2 x 20 at the end of a curve. Equal successes (none,
on a hard task early on) are decided by those episodes' mean return (`record_rank`). Those evaluations are
cached in `RUN/screen-eval/` (trainer/studies/eval_cache.py), so a rerun plays only what is new.

With `--proposals 1,8` each finished trial also plays those episodes at each K (how many proposals the critic
chooses among when acting; both methods' TD targets use one, so K changes acting only) and is scored at its best
K, which the rerun grid then acts at, online collection included. Every method gets the same K list. The best of
several tries is optimistic by the extra tries; the rerun's test seeds are the check.
Each other finished trial is set against its method's choice on those same episodes (`− chosen (paired)`):
where that interval holds 0, the choice is within the noise of the screen's episodes, and the rerun's seeds
decide.

Writes `<out>/screen.md`: one row per trial (its differing knobs, the curve, the score, chosen or not).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml

from trainer.agents.knobs import reads
from trainer.config import flatten
from trainer.errors import ConfigError
from trainer.intervals import paired_difference
from trainer.studies.compare import run_directories
from trainer.studies.compare_runs import read_csv
from trainer.studies.markdown import table
from trainer.studies.report import method_label
from trainer.studies.run_cost import cost_text, precision_segments, training_seconds

IGNORED_KNOBS = {"out", "seed", "dataset_path", "dataset_dir", "device", "threads", "agent.method", "agent.precision"}


@dataclasses.dataclass
class ScreenTrial:
    path: Path
    method: str
    steps: int
    knobs: dict          # flattened config
    curve: list[tuple[int, float]]  # (step, validation success), offline evaluations only
    evaluated: dict | None = None   # `--episodes`: its offline end on that many validation episodes, at its best K
    by_k: dict = dataclasses.field(default_factory=dict)  # K -> that evaluation at K (`--proposals`)
    train_seconds: float | None = None  # what it cost (trainer/studies/run_cost.py)
    precisions: list = dataclasses.field(default_factory=list)

    @property
    def finished(self) -> bool:
        return bool(self.curve) and self.curve[-1][0] >= self.steps

    def reads(self, key: str) -> bool:
        """Whether this trial's method reads the flattened config key (`agent.tau`: not FEdit)."""
        return not key.startswith("agent.") or reads(self.knobs["agent.method"], key.removeprefix("agent."))

    def score(self, last: int) -> float | None:
        if self.evaluated is not None:
            return self.evaluated["success"]
        return sum(s for _, s in self.curve[-last:]) / len(self.curve[-last:]) if self.curve else None


def load(run: Path) -> ScreenTrial:
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    rows = read_csv(run / "eval.csv") if (run / "eval.csv").exists() else []
    curve = [(int(float(r["step"])), float(r["success"])) for r in rows if r["phase"] == "offline"]
    return ScreenTrial(run, method_label(cfg), int(cfg["steps"]), flatten(cfg), curve,
                       train_seconds=training_seconds(run), precisions=precision_segments(run))


def record_rank(record: dict) -> tuple[float, float]:
    """An evaluation's success, then its episodes' mean return: where no episode or the same number succeed (a hard
    task early on), the return still tells more time spent with part of the task done."""
    return record["success"], record.get("mean_return", float("-inf"))


def best_record(records) -> dict:
    return max(records, key=record_rank)


def evaluate_finished(trials: list[ScreenTrial], episodes: int, seed: int, proposals: tuple[int, ...] = (),
                      progress: bool = False) -> None:
    """Score each finished trial on `episodes` validation episodes from `seed`, played from its offline end, at
    each K of `proposals` (none: its own K); it acts at the best."""
    from trainer.policy import Policy
    from trainer.studies.compare import load_trial, offline_end
    from trainer.studies.eval_cache import cached_evaluation

    for t in trials:
        path = offline_end(load_trial(t.path)) if t.finished else None
        if path is None:
            continue
        for k in proposals or (None,):
            record = cached_evaluation(t.path / "screen-eval", path, episodes, seed,
                                       lambda p=path, k=k: Policy.load(p, num_proposals=k), k=k, progress=progress)
            t.by_k[record["K"]] = record
            print(f"{t.path.name}: {record['success']:.2f} on {episodes} validation episodes at K {record['K']}",
                  flush=True)
        t.evaluated = best_record(t.by_k.values())


def differing(trials: list[ScreenTrial]) -> list[str]:
    """The config keys whose values are not the same in every trial that reads them (what the screen varies): a
    knob one method ignores (PReFlow's edit_scale, FEdit's tau) does not count as varied by its default."""
    keys = sorted({k for t in trials for k in t.knobs} - IGNORED_KNOBS)
    return [k for k in keys if len({repr(t.knobs.get(k)) for t in trials if t.reads(k)}) > 1]


def rank(t: ScreenTrial, last: int) -> tuple[float, float]:
    """A trial's evaluation as `record_rank` orders it; a curve's score alone where it has none."""
    return record_rank(t.evaluated) if t.evaluated is not None else (t.score(last), float("-inf"))


def choose(trials: list[ScreenTrial], last: int) -> dict[str, ScreenTrial]:
    best: dict[str, ScreenTrial] = {}
    for t in trials:
        if t.finished and (t.method not in best or rank(t, last) > rank(best[t.method], last)):
            best[t.method] = t
    return best


def versus_chosen(t: ScreenTrial, best: dict[str, ScreenTrial]) -> dict | None:
    """A finished trial's success minus its method's chosen trial's, paired over the same validation episodes: how
    clear the choice is. An interval that holds 0 says the screen chose within the noise of its episodes."""
    chosen = best.get(t.method)
    if chosen is None or chosen is t or not t.finished or t.evaluated is None or chosen.evaluated is None:
        return None
    mean, low, high = paired_difference(t.evaluated["successes"], chosen.evaluated["successes"])
    return {"mean": mean, "low": low, "high": high}


def _versus_text(d: dict | None) -> str:
    return "" if d is None else f"{d['mean']:+.2f} [{d['low']:+.2f}, {d['high']:+.2f}]"


def _score_text(t: ScreenTrial, score: float | None) -> str:
    if score is None:
        return ""
    if t.evaluated is not None:
        lo, hi = t.evaluated["ci95"]
        ret = t.evaluated.get("mean_return")
        return f"{score:.2f} [{lo:.2f}, {hi:.2f}]" + ("" if ret is None else f", return {ret:.0f}")
    return f"{score:.2f}" + ("" if t.finished else " (running)")


def _by_k_text(t: ScreenTrial) -> str:
    return " · ".join(f"K {k}: {r['success']:.2f}" for k, r in sorted(t.by_k.items()))


def acting_k(t: ScreenTrial) -> int | None:
    """The K a trial was chosen to act at, where the screen tried more than one."""
    return t.evaluated["K"] if t.evaluated is not None and len(t.by_k) > 1 else None


def markdown(trials: list[ScreenTrial], last: int) -> str:
    keys, best = differing(trials), choose(trials, last)
    several_k = any(len(t.by_k) > 1 for t in trials)
    steps = sorted({s for t in trials for s, _ in t.curve})
    evaluated = [t.evaluated for t in trials if t.evaluated is not None]
    rule = (f"score = success on {evaluated[0]['episodes']} validation episodes from seed {evaluated[0]['seed']}, "
            "played from each finished trial's offline end (the same episodes for every trial)" if evaluated
            else f"score = mean of the last {last}")
    header = ["trial", "method", *(k.removeprefix("agent.") for k in keys), *(f"{s // 1000}k" for s in steps),
              "score", *(["by K", "acting K"] if several_k else []), *(["− chosen (paired)"] if evaluated else []),
              "chosen", "training"]
    rows = []
    for t in trials:
        at = dict(t.curve)
        rows.append([t.path.name, t.method, *(t.knobs.get(k, "") if t.reads(k) else "–" for k in keys),
                     *(f"{at[s]:.2f}" if s in at else "" for s in steps), _score_text(t, t.score(last)),
                     *([_by_k_text(t), str(acting_k(t) or "")] if several_k else []),
                     *([_versus_text(versus_chosen(t, best))] if evaluated else []),
                     "**yes**" if best.get(t.method) is t else "", cost_text(t.train_seconds, t.precisions)])
    hours = sum(t.train_seconds or 0.0 for t in trials) / 3600
    lines = ["Offline screening: validation success (seeds 10000+) at every evaluation; "
             f"{rule}; the best finished trial of each method is chosen.", "", *table(header, rows), "",
             f"Training: {hours:.1f} core-hours over {len(trials)} trials (each trial's `train_seconds`, every "
             "segment summed, 1 thread; the validation episodes played here are not included). The training "
             "column also names where a trial resumed at another precision (a machine with bf16 kernels)."]
    return "\n".join(lines) + "\n"


def rerun_grid(trials: list[ScreenTrial], last: int, seeds: list[int]) -> dict:
    """A `preflow sweep` grid file for the comparison rerun: seeds x the chosen trials' methods, each method with
    the chosen trial's values of every knob the screen varied (`per_value`), on the chosen trials' recipe. A chosen
    trial copied in as its method's `seed=S` cell (its own seed) resumes from its offline end into the online phase."""
    best, keys = choose(trials, last), differing(trials)
    if not best:
        raise ConfigError("no screening trial has finished: nothing to rerun")
    methods = {t.knobs["agent.method"]: t for t in best.values()}
    screened = {m: {k: t.knobs[k] for k in keys if k in t.knobs and t.reads(k)} for m, t in methods.items()}
    for m, t in methods.items():
        if acting_k(t) is not None:
            screened[m]["agent.num_proposals"] = acting_k(t)
    return {"grid": {"seed": seeds, "method": list(methods)}, "per_value": {"method": screened},
            "screened": {m: {"run": str(t.path), "score": t.score(last), "seed": t.knobs.get("seed")}
                         for m, t in methods.items()}}


def screen(paths: list[Path], last: int = 2, out: Path | None = None, rerun: Path | None = None,
           seeds: tuple[int, ...] = (0, 1), episodes: int = 0, seed: int = 10000,
           proposals: tuple[int, ...] = ()) -> dict:
    if last < 1:
        raise ConfigError(f"--last must be at least 1, got {last}")
    trials = [load(d) for d in run_directories(paths)]
    if proposals and episodes <= 0:
        raise ConfigError("--proposals plays validation episodes at each K: give --episodes N too")
    if any(k < 1 for k in proposals):
        raise ConfigError(f"--proposals: every K must be at least 1, got {list(proposals)}")
    if episodes > 0:
        evaluate_finished(trials, episodes, seed, proposals)
    text = markdown(trials, last)
    print(text)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "screen.md").write_text(text)
    best = choose(trials, last)
    if rerun is not None:
        rerun.parent.mkdir(parents=True, exist_ok=True)
        rerun.write_text("# Written by preflow screen: the comparison rerun of the chosen configurations\n"
                         + yaml.safe_dump(rerun_grid(trials, last, list(seeds)), sort_keys=False))
    return {"last": last, "knobs": differing(trials),
            "trials": [{"run": str(t.path), "method": t.method, "curve": t.curve, "score": t.score(last),
                        "evaluated": t.evaluated, "acting_k": acting_k(t),
                        "by_k": {str(k): r["success"] for k, r in sorted(t.by_k.items())},
                        "finished": t.finished, "chosen": best.get(t.method) is t,
                        "train_seconds": t.train_seconds, "precisions": t.precisions,
                        "versus_chosen": versus_chosen(t, best)}
                       for t in trials],
            "chosen": {m: str(t.path) for m, t in best.items()}}


def add_arguments(p) -> None:
    p.add_argument("paths", nargs="+", help="a sweep directory (one run directory per trial) or run directories")
    p.add_argument("--last", type=int, default=2, help="validation evaluations averaged into a trial's score")
    p.add_argument("--out", help="write screen.md here")
    p.add_argument("--rerun-grid", metavar="YAML", help="write a `preflow sweep` grid file: --seeds x each method's "
                                                        "chosen configuration (its knobs as per_value)")
    p.add_argument("--seeds", default="0,1", help="the rerun grid's seeds (default 0,1)")
    p.add_argument("--episodes", type=int, default=0, help="score each finished trial on this many validation "
                                                           "episodes from its offline end (default 0: the curve)")
    p.add_argument("--seed", type=int, default=10000, help="first seed of those episodes (validation: 10000+)")
    p.add_argument("--proposals", default="", help="with --episodes: play them at each K of this list (1,8) and "
                                                   "score each trial at its best K, the K its rerun acts at")


def run(args) -> dict:
    return screen([Path(p).expanduser() for p in args.paths], args.last, Path(args.out) if args.out else None,
                  Path(args.rerun_grid) if args.rerun_grid else None, tuple(int(s) for s in args.seeds.split(",")),
                  args.episodes, args.seed, _int_list(args.proposals, "--proposals"))


def _int_list(text: str, flag: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ConfigError(f"{flag}: expected integers separated by commas, got {text!r}") from None
