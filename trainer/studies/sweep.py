r"""Grids of training runs as Ray tasks: a local Ray instance by default, or an existing cluster.

    preflow sweep --out runs/sweep1 --workers 2 \
        --grid env=cube-single-play-singletask-task1-v0,cube-single-play-singletask-task2-v0 \
        --grid seed=0,1,2 --grid agent.refinement=flow,gaussian,none \
        --set steps=20000 --set dataset_dir=data/cube-single
    preflow sweep --grid-file grid.yaml --out runs/sweep1 --address ray://head:10001   # a cluster
    preflow sweep --grid-file grid.yaml --out runs/sweep1 --gpus-per-trial 0.5        # two trials per GPU
    preflow report runs/sweep1

Each trial is one `preflow train` in a fresh subprocess writing `<out>/<trial>/`. A trial is finished
when its `summary.json` exists; running the same command again skips finished trials and retries the
failed or killed ones (with `--resume` where a checkpoint exists). `<out>/sweep.json` records the
status, return code, wall time and log file of every trial. Two sweeps may share one folder (two lanes, each
with its own workers, a grid file each or the same): a trial another process trains (trainer/run_lock.py) is
left to it, and each sweep merges its results into sweep.json as that file is when it writes.

With `--gpus-per-trial G` each trial asks Ray for G GPUs (0.5: two trials share one) and trains with
`device=cuda` (Ray sets CUDA_VISIBLE_DEVICES for it, so `cuda` is the GPU it was given); without it trials
ask for one CPU each and train on the CPU.

Ray binds its servers to this machine's IP address even for a local instance (it resolves 127.0.0.1
to the node IP). To keep a local sweep private, run it in a loopback-only network namespace, as the
tests do: `unshare --net sh -c 'ip link set lo up && exec preflow sweep ...'`.
"""
from __future__ import annotations

import fcntl
import itertools
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import yaml

from trainer import run_lock
from trainer.atomic import atomic_file
from trainer.errors import ConfigError


def _assignments(items: list[str] | None) -> list[tuple[str, str]]:
    pairs = []
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq or not value:
            raise ConfigError(f"expected key=value, got {item!r}")
        pairs.append((key.strip(), value.strip()))
    return pairs


def parse_grid(items: list[str] | None) -> dict[str, list[str]]:
    """`--grid key=v1,v2` -> {key: [v1, v2]}."""
    return {key: [v.strip() for v in values.split(",")] for key, values in _assignments(items)}


def parse_settings(items: list[str] | None) -> dict[str, str]:
    """`--set key=value` -> {key: value}: one value, commas and all (`--set agent.hidden=256,256`)."""
    return dict(_assignments(items))


def expand_grid(grid: dict[str, list], base: dict[str, object],
                per_value: dict[str, dict[str, dict]] | None = None) -> list[dict[str, str]]:
    """The cross product of `grid` over `base`. `per_value` adds the settings that belong to one value of a
    grid key, e.g. {method: {qam: {agent.kappa: 0.5}}}: each method keeps its own published settings while
    the grid crosses methods with seeds (trial names still come from the grid keys alone)."""
    keys = list(grid)
    trials = []
    for combo in itertools.product(*(grid[k] for k in keys)):
        trial = {**{k: str(v) for k, v in base.items()}, **{k: str(v) for k, v in zip(keys, combo)}}
        for key, table in (per_value or {}).items():
            trial.update({k: str(v) for k, v in (table.get(trial.get(key)) or {}).items()})
        trials.append(trial)
    return trials


def trial_name(trial: dict[str, str], grid_keys: list[str]) -> str:
    parts = []
    for k in grid_keys:
        v = trial[k]
        v = re.sub(r"-v0$", "", v.replace("-play-singletask-", "-")) if k == "env" else v
        parts.append(f"{k.split('.')[-1]}={v}")
    return re.sub(r"[^A-Za-z0-9_.=,-]", "_", "__".join(parts)) or "trial"


def train_command(trial: dict[str, str], run_dir: Path) -> list[str]:
    cmd = [sys.executable, "-m", "preflow_ros.cli", "train", "--out", str(run_dir), "--no-progress"]
    for k, v in trial.items():
        cmd.append(f"--{k}={v}")
    if (run_dir / "checkpoint" / "train_state.json").exists():
        cmd.append("--resume")  # a killed or failed trial continues from its last checkpoint
    return cmd


ELSEWHERE = "trained elsewhere"  # a trial another process trains: reported by it, not here


def run_trial(name: str, trial: dict[str, str], run_dir: str) -> dict:
    """Executed inside a Ray worker: one training subprocess, its output to <run_dir>/train.log. What to do is
    decided here, as the trial starts, not when it was queued: another sweep on this folder may have finished the
    trial, be training it, or have left a checkpoint to resume since."""
    run_dir = Path(run_dir)
    if (run_dir / "summary.json").exists():
        return {"name": name, "status": "done", "skipped": True}
    if run_lock.busy(run_dir):
        return {"name": name, "status": ELSEWHERE}
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd, t0 = train_command(trial, run_dir), time.time()
    with open(run_dir / "train.log", "ab") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
    if rc != 0 and run_lock.busy(run_dir):  # the other sweep took it between the check and the start
        return {"name": name, "status": ELSEWHERE}
    return {"name": name, "returncode": rc, "wall_time_s": time.time() - t0, "log": str(run_dir / "train.log"),
            "resumed": "--resume" in cmd,
            "status": "done" if rc == 0 and (run_dir / "summary.json").exists() else "failed"}


def _init_ray(address: str | None, workers: int):
    import ray

    if address:
        ray.init(address=address, log_to_driver=False)
    else:  # a private local instance: no dashboard, workers = CPUs granted
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
    return ray


def check_gpus(gpus_per_trial: float, available: float) -> None:
    """Before any trial starts: a task asking for GPUs a cluster lacks would wait forever."""
    if gpus_per_trial < 0:
        raise ConfigError(f"--gpus-per-trial must be >= 0, got {gpus_per_trial}")
    if gpus_per_trial > 0 and available < gpus_per_trial:
        raise ConfigError(f"--gpus-per-trial {gpus_per_trial:g}, but Ray sees {available:g} GPU(s): a trial could "
                          "never be scheduled (drop --gpus-per-trial to train on the CPU)")


def with_device(trial: dict[str, str], gpus_per_trial: float) -> dict[str, str]:
    """A trial on its Ray resources: `device=cuda` when it was given GPUs and does not name a device itself."""
    return {"device": "cuda", **trial} if gpus_per_trial > 0 else trial


def sweep(trials: list[dict[str, str]], grid_keys: list[str], out: Path, workers: int = 2,
          address: str | None = None, gpus_per_trial: float = 0.0) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    status_path = out / "sweep.json"
    previous = {t["name"]: t for t in json.loads(status_path.read_text())} if status_path.exists() else {}
    todo, results = [], []
    for trial in trials:
        name = trial_name(trial, grid_keys)
        if (out / name / "summary.json").exists():
            results.append({**previous.get(name, {}), "name": name, "status": "done", "skipped": True})
        else:
            todo.append((name, with_device(trial, gpus_per_trial), str(out / name)))
    if todo:
        ray = _init_ray(address, workers)
        try:
            check_gpus(gpus_per_trial, ray.cluster_resources().get("GPU", 0.0))
            remote = ray.remote(num_cpus=1, num_gpus=gpus_per_trial)(run_trial)
            pending = {remote.remote(*t): t[0] for t in todo}
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    name = pending.pop(ref)
                    try:
                        res = ray.get(ref)
                    except Exception as e:  # a worker that died: the trial is reported, not the sweep
                        res = {"name": name, "status": "failed", "error": repr(e)}
                    results.append(res)
                    print(f"[sweep] {name}: " + ("trained by another process, left to it" if res["status"] == ELSEWHERE
                          else f"{res['status']} ({res.get('wall_time_s', 0):.0f} s)"), flush=True)
                    _write_status(status_path, results, previous)
        finally:
            ray.shutdown()
    _write_status(status_path, results, previous)
    return results


def _write_status(path: Path, results: list[dict], previous: dict) -> None:
    """Merge this sweep's results into the status file as it is now: another sweep on the same folder (a second
    lane) may have written its own since this one started."""
    with open(path.with_name(".sweep.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        current = {t["name"]: t for t in json.loads(path.read_text())} if path.exists() else previous
        # Another process's trial is its to report; a finished one found here keeps the record of its training.
        ours = {r["name"]: r for r in results if r["status"] != ELSEWHERE
                and not (r.get("skipped") and r["name"] in current)}
        merged = {**current, **ours}
        with atomic_file(path) as f:
            f.write(json.dumps(list(merged.values()), indent=2).encode())


def add_arguments(p) -> None:
    p.add_argument("--out", required=True, help="sweep directory: one run directory per trial")
    p.add_argument("--grid", action="append", help="key=v1,v2,... (repeatable); keys as for `preflow train`")
    p.add_argument("--set", action="append", help="key=value applied to every trial (repeatable)")
    p.add_argument("--grid-file", help="YAML with `grid: {key: [values]}`, `base: {key: value}` and optionally "
                                       "`per_value: {key: {value: {key: value}}}` (settings that go with one value)")
    p.add_argument("--workers", type=int, default=2, help="parallel trials on a local Ray instance")
    p.add_argument("--address", default=None, help="an existing Ray cluster (e.g. ray://head:10001)")
    p.add_argument("--gpus-per-trial", type=float, default=0.0, metavar="G",
                   help="GPUs each trial asks Ray for (fractions share a GPU); trials then train with device=cuda. "
                        "Default 0: CPU trials, one CPU each")


def run(args) -> dict:
    grid, base, per_value = {}, {}, {}
    if args.grid_file:
        spec = yaml.safe_load(Path(args.grid_file).read_text()) or {}
        grid.update({k: list(v) for k, v in (spec.get("grid") or {}).items()})
        base.update(spec.get("base") or {})
        per_value = {k: {str(v): o for v, o in (table or {}).items()}
                     for k, table in (spec.get("per_value") or {}).items()}
    grid.update(parse_grid(args.grid))
    base.update(parse_settings(args.set))
    if not grid:
        raise ConfigError("nothing to sweep: give --grid key=v1,v2 or --grid-file")
    results = sweep(expand_grid(grid, base, per_value), list(grid), Path(args.out), args.workers, args.address,
                    args.gpus_per_trial)
    failed = [r["name"] for r in results if r["status"] not in ("done", ELSEWHERE)]
    elsewhere = [r["name"] for r in results if r["status"] == ELSEWHERE]
    print(f"[sweep] {sum(r['status'] == 'done' for r in results)}/{len(results)} trials done" +
          (f"; trained by another process: {elsewhere}" if elsewhere else "") +
          (f"; failed (rerun the same command to retry): {failed}" if failed else ""))
    return {"out": args.out, "trials": results, "failed": failed, "elsewhere": elsewhere}
