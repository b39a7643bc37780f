"""QAM's published success curves for one task, at the offline and online points this project's budgets reach.

    git clone https://github.com/ColinQiyangLi/qam /tmp/qam
    python scripts/qam_exp_data.py /tmp/qam/exp_data/qam-exp-data.pkl cube-double-play-singletask-task1-v0

QAM releases its results as a pickle: a dict keyed by (task, method) of (30, 12) arrays, success at every 50k
steps for 12 seeds (20 offline points to 1M gradient steps, then 10 online points every 50k env steps; RLPD,
online only, has 10). A pickle can run code when loaded, so this reads it with an unpickler that builds numpy
arrays and nothing else and refuses any other class. Nothing in the product reads pickles.
"""
from __future__ import annotations

import argparse
import pickle

import numpy as np

_NUMPY_ONLY = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
               ("numpy", "ndarray"), ("numpy", "dtype"),
               ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar")}
OFFLINE_POINTS = 20  # 50k, 100k, ..., 1M gradient steps


class NumpyOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in _NUMPY_ONLY:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only numpy arrays are expected")


def curves(path: str, task: str) -> dict[str, np.ndarray]:
    with open(path, "rb") as f:
        data = NumpyOnlyUnpickler(f).load()
    return {method: np.asarray(v, dtype=float) for (name, method), v in data.items() if name == task}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("pickle", help="exp_data/qam-exp-data.pkl from a clone of ColinQiyangLi/qam")
    p.add_argument("task", help="e.g. cube-double-play-singletask-task1-v0")
    args = p.parse_args()
    found = curves(args.pickle, args.task)
    if not found:
        raise SystemExit(f"no curves for {args.task} in {args.pickle}")
    offline = ["50k", "100k", "200k", "1M"]
    print(f"{args.task}: success %, mean over 12 seeds")
    print("| method | offline " + " | offline ".join(offline) + " | +50k online | +250k online |")
    print("|---|" + "---|" * (len(offline) + 2))
    for method, a in sorted(found.items()):
        mean = 100 * a.mean(axis=1)
        if len(mean) < OFFLINE_POINTS:  # RLPD: online from scratch, no offline phase
            print(f"| {method} | " + " | ".join("–" for _ in offline) + f" | {mean[0]:.0f} | {mean[4]:.0f} |")
            continue
        cells = [mean[0], mean[1], mean[3], mean[OFFLINE_POINTS - 1], mean[OFFLINE_POINTS], mean[OFFLINE_POINTS + 4]]
        print(f"| {method} | " + " | ".join(f"{c:.0f}" for c in cells) + " |")


if __name__ == "__main__":
    main()
