"""Deploy, record, fine-tune, redeploy: the robot loop as one command.

    preflow improve --checkpoint runs/cs1/snapshots/step_0010000 --rounds 3 --episodes 10 --steps 2000 \\
        --dataset-path data/cube-single-play-v0.npz --out runs/improve

Each round serves the current checkpoint with sim_bridge + policy_node over ROS (as `preflow demo`),
records `--episodes` episodes as bags (fresh seeds each round), fine-tunes `--steps` gradient steps on
every bag recorded so far (in union with `--dataset-path` when given: `preflow train --checkpoint
--bags`), and deploys the result in the next round. After each round the new checkpoint is evaluated
in process on held-out seeds (`--eval-seed`, never served). With `--control` the rounds take the same
gradient steps on the offline data alone: no new episodes, the baseline the loop must beat.

<out>/round_NN/{serve,train,eval.json} keep each round's bags, checkpoint and evaluation; `rounds.csv`
and `rounds.png` summarise. A killed run continues at the round it was in (finished parts are kept;
a fine-tune resumes from its own checkpoint).
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import torch

from preflow_ros.bags.finetune import BagOptions, finetune
from preflow_ros.bags.reader import read_episode
from preflow_ros.graph import demo
from trainer.errors import ConfigError
from trainer.evaluation import evaluate
from trainer.field_help import add_field_argument
from trainer.policy import EMBEDDED_POLICY, Policy
from trainer.run_config import train_config
from trainer.train import train

EVAL_SEED = 700_000  # held-out seeds: far from demo/eval defaults and from the served seeds


def add_arguments(p) -> None:
    p.add_argument("--checkpoint", default=None, help="starting checkpoint (default: the embedded policy)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--episodes", type=int, default=10, help="episodes recorded per round")
    p.add_argument("--steps", type=int, default=2000, help="fine-tuning gradient steps per round")
    p.add_argument("--dataset-path", default=None, help="offline data to fine-tune on in union with the bags")
    p.add_argument("--out", default="runs/improve")
    p.add_argument("--seed", type=int, default=100_000, help="base seed of the served episodes")
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    add_field_argument(p, BagOptions, "share", "--bags-share", type=float, default=0.5, unset="default 0.5")
    p.add_argument("--control", action="store_true", help="no new data: fine-tune on --dataset-path alone")
    p.add_argument("--threads", type=int, default=1, help="torch threads for fine-tuning and evaluation")
    p.add_argument("--device", default="auto", metavar="auto|cpu|cuda|cuda:N",
                   help="where fine-tuning and evaluation compute (default auto: CUDA when present); the served "
                        "policy node keeps its own `device` parameter")


def _serve(checkpoint: str | None, out: Path, episodes: int, seed: int) -> list[Path]:
    bags = out / "bags"
    done = sorted(bags.glob("episode_*.mcap")) if bags.exists() else []
    if len([b for b in done if not b.name.endswith(".incomplete.mcap")]) < episodes:
        if bags.exists():  # an interrupted serve: record the round again from its first seed
            for b in bags.iterdir():
                b.rename(b.with_name(b.name + ".interrupted"))
        demo.serve(demo.DemoOptions(episodes, str(out), seed, checkpoint, rerun=False, timeout=3600.0))
    return sorted(b for b in bags.glob("episode_*.mcap") if not b.name.endswith(".incomplete.mcap"))


def _finetune(start: str | None, bag_dirs: list[Path], args, out: Path) -> Path:
    ckpt = out / "checkpoint"
    if (out / "summary.json").exists():
        return ckpt
    cfg = train_config(checkpoint=start or str(EMBEDDED_POLICY), dataset_path=args.dataset_path, out=str(out),
                       steps=args.steps, seed=0, eval_episodes=0, threads=args.threads, log_interval=100,
                       save_interval=500, snapshot_interval=0, device=args.device)
    if bag_dirs:
        share = args.bags_share if args.dataset_path else None
        finetune(cfg, BagOptions(",".join(map(str, bag_dirs)), share=share), resume=ckpt.exists(), progress=False)
    else:  # the control: the offline data alone
        train(cfg, resume=ckpt.exists(), progress=False)
    return ckpt


def _evaluate(checkpoint: str | None, args, path: Path) -> dict:
    if path.exists():
        return json.loads(path.read_text())
    torch.set_num_threads(args.threads)
    result = evaluate(Policy.load(checkpoint, args.device), episodes=args.eval_episodes, seed=args.eval_seed,
                      progress=False)
    payload = {"checkpoint": str(checkpoint or "embedded"), **result.as_dict()}
    path.write_text(json.dumps(payload, indent=2))
    return payload


def run(args) -> dict:
    if args.control and not args.dataset_path:
        raise ConfigError("--control fine-tunes on the offline data alone: give --dataset-path")
    if args.rounds < 1 or args.episodes < 1 or args.steps < 1:
        raise ConfigError("--rounds, --episodes and --steps must be >= 1")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = [_row(0, "start", args.checkpoint, 0, None, _evaluate(args.checkpoint, args, out / "eval_start.json"))]
    current, bag_dirs = args.checkpoint, []
    for r in range(args.rounds):
        rd = out / f"round_{r:02d}"
        served = None
        if not args.control:
            bags = _serve(current, rd / "serve", args.episodes, args.seed + r * args.episodes)
            bag_dirs.append(rd / "serve" / "bags")
            served = _served_success(bags)
        current = str(_finetune(current, bag_dirs, args, rd / "train"))
        row = _row(r + 1, "control" if args.control else "improve", current, sum(_count(d) for d in bag_dirs),
                   served, _evaluate(current, args, rd / "eval.json"))
        rows.append(row)
        _write_rounds(out, rows)
        print(f"round {r + 1}/{args.rounds}: recorded {row['episodes_recorded']} episodes "
              f"(served success {row['served_success']}), eval success {row['eval_success']:.2f} "
              f"({row['eval_ci_low']:.2f}-{row['eval_ci_high']:.2f}) on seeds {args.eval_seed}+")
    _write_rounds(out, rows)
    plot_rounds([out], out / "rounds.png")
    return {"out": str(out), "rounds": rows, "final_checkpoint": current}


def _count(bag_dir: Path) -> int:
    return len([b for b in bag_dir.glob("episode_*.mcap") if not b.name.endswith(".incomplete.mcap")])


def _served_success(bags: list[Path]) -> float:
    outcomes = [bool(read_episode(b).outcome.get("success")) for b in bags]
    return sum(outcomes) / max(1, len(outcomes))


def _row(round_index: int, kind: str, checkpoint, recorded: int, served, ev: dict) -> dict:
    lo, hi = ev["success_ci95"]
    return {"round": round_index, "kind": kind, "checkpoint": str(checkpoint or "embedded"),
            "episodes_recorded": recorded, "served_success": "" if served is None else round(served, 3),
            "eval_success": ev["success_rate"], "eval_ci_low": lo, "eval_ci_high": hi,
            "eval_episodes": ev["episodes"]}


def _write_rounds(out: Path, rows: list[dict]) -> None:
    with open(out / "rounds.csv", "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def plot_rounds(dirs: list[Path], path: Path) -> Path:
    """Evaluation success per round (95% Wilson CI) of one or more `preflow improve` runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for d in dirs:
        with open(Path(d) / "rounds.csv") as f:
            rows = list(csv.DictReader(f))
        x = [int(r["round"]) for r in rows]
        y = [100 * float(r["eval_success"]) for r in rows]
        err = [[100 * (float(r["eval_success"]) - float(r["eval_ci_low"])) for r in rows],
               [100 * (float(r["eval_ci_high"]) - float(r["eval_success"])) for r in rows]]
        label = rows[-1]["kind"] if len(rows) > 1 else Path(d).name
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=f"{label} ({Path(d).name})")
    ax.set(xlabel="round (0 = starting checkpoint)", ylabel="success on held-out seeds (%)", ylim=(-2, 102),
           title="preflow improve: success per round (95% CI)")
    ax.set_xticks(sorted({int(r) for d in dirs for r in _rounds(d)}))
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _rounds(d) -> list[str]:
    with open(Path(d) / "rounds.csv") as f:
        return [r["round"] for r in csv.DictReader(f)]
