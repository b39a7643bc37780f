"""Table and plot of a `scripts/delay_sweep.sh` directory (one `preflow eval --json` per delay and strategy).

    python scripts/delay_table.py docs/results/realtime/cube-single-task1 [more dirs...]

Writes <dir>/table.md for each directory and a plot, <dir>/delay.png for one directory or
<first dir>/../delay.png with a column per directory: success (95% CI) and the switch jump over the
motion inside chunks, against the delay d.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from trainer.execution import STRATEGIES

COLORS = {"hold": "tab:gray", "naive": "tab:red", "replace": "tab:blue", "rtc": "tab:green"}


def rows(out: Path) -> list[dict]:
    return sorted((json.loads(p.read_text()) for p in out.glob("d*_*.json")),
                  key=lambda r: (r["inference_delay"], STRATEGIES.index(r["execution"])))


def ratio(r: dict) -> float:
    return r["mean_switch_jump"] / r["mean_inner_delta"] if r["mean_inner_delta"] else math.nan


def table(out: Path) -> str:
    lines = ["| d | execution | success (95% CI) | mean length | switch jump | inside chunks | ratio | holding |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows(out):
        lo, hi = r["success_ci95"]
        lines.append(f"| {r['inference_delay']} | {r['execution']} | {r['success_rate']:.2f} ({lo:.2f}-{hi:.2f}) | "
                     f"{r['mean_episode_length']:.1f} | {r['mean_switch_jump']:.3f} | {r['mean_inner_delta']:.3f} | "
                     f"{ratio(r):.2f} | {100 * r['hold_fraction']:.0f}% |")
    return "\n".join(lines) + "\n"


def plot(dirs: list[Path], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(dirs), figsize=(5 * len(dirs), 6.5), squeeze=False, sharex=True)
    for col, out in enumerate(dirs):
        data = rows(out)
        for s in STRATEGIES:
            mine = [r for r in data if r["execution"] == s]
            if not mine:
                continue
            d = [r["inference_delay"] for r in mine]
            lo = [max(0.0, r["success_rate"] - r["success_ci95"][0]) for r in mine]
            hi = [max(0.0, r["success_ci95"][1] - r["success_rate"]) for r in mine]
            axes[0, col].errorbar(d, [r["success_rate"] for r in mine], yerr=[lo, hi], marker="o", capsize=3,
                                  color=COLORS[s], label=s)
            axes[1, col].plot(d, [ratio(r) for r in mine], marker="o", color=COLORS[s], label=s)
        axes[0, col].set_title(out.name)
        axes[0, col].set_ylabel("success (95% CI)")
        axes[0, col].set_ylim(-0.02, 1.02)
        axes[1, col].set_ylabel("switch jump / motion inside chunks")
        axes[1, col].axhline(1.0, color="k", lw=0.5, ls=":")
        axes[1, col].set_xlabel("inference delay d (control steps; h = 5)")
        axes[0, col].legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    dirs = [Path(a) for a in sys.argv[1:]]
    for out in dirs:
        text = table(out)
        (out / "table.md").write_text(text)
        print(f"{out}:\n{text}")
    path = dirs[0] / "delay.png" if len(dirs) == 1 else dirs[0].parent / "delay.png"
    plot(dirs, path)
    print(f"plot -> {path}")


if __name__ == "__main__":
    main()
