#!/usr/bin/env bash
# Reproduce docs/results.md: datasets, the four sweeps, the reports. About 2½ h on 2 CPU cores.
#   bash scripts/results.sh            # everything; finished trials are skipped on a rerun
# Each sweep runs on a private local Ray instance inside a loopback-only network namespace
# (Ray binds to the node IP otherwise); drop the `in_netns` prefix on a machine where that is fine.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
. "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
export OMP_NUM_THREADS=1  # one torch thread per trial, one trial per core
CONFIG=trainer/configs/results/cpu-small.yaml
in_netns() { unshare --net sh -c 'ip link set lo up && exec "$@"' sh "$@"; }

[ -f data/cube-single-400/cube-single-play-v0.npz ] ||
    preflow data generate --domain cube-single --episodes 400 --seed 0 --out data/cube-single-400
[ -f data/cube-double-300/cube-double-play-v0.npz ] ||
    preflow data generate --domain cube-double --episodes 300 --seed 0 --out data/cube-double-300

# 1. cube-single, 5 tasks x 3 seeds, offline -> online PReFlow (K = 1).
in_netns preflow sweep --out runs/results/cube-single --workers 2 \
    --grid env=cube-single-task1,cube-single-task2,cube-single-task3,cube-single-task4,cube-single-task5 \
    --grid seed=0,1,2 --set config=$CONFIG --set dataset_dir=data/cube-single-400

# 2. Refinement-class ablation (none / Gaussian / flow, K = 1), offline, on cube-double task1 ...
in_netns preflow sweep --out runs/results/ablation-cube-double --workers 2 \
    --grid env=cube-double-task1 --grid seed=0,1,2 --grid agent.refinement=none,gaussian,flow \
    --set config=$CONFIG --set online_steps=0 --set dataset_dir=data/cube-double-300

# ... and on cube-single task1, whose flow arm is sweep 1's offline column (same config).
in_netns preflow sweep --out runs/results/ablation-cube-single --workers 2 \
    --grid env=cube-single-task1 --grid seed=0,1,2 --grid agent.refinement=none,gaussian \
    --set config=$CONFIG --set online_steps=0 --set dataset_dir=data/cube-single-400

# 3. The QAM baseline on cube-single task1, offline -> online, same budget.
in_netns preflow sweep --out runs/results/qam-cube-single --workers 2 \
    --grid env=cube-single-task1 --grid seed=0,1,2 \
    --set method=qam --set config=$CONFIG --set dataset_dir=data/cube-single-400

# Keep what the report reads (config, evaluations, losses, summary) under docs/results/runs, so the
# tables re-render without training: preflow report docs/results/runs/cube-single
for sweep in cube-single ablation-cube-double ablation-cube-single qam-cube-single; do
    for trial in runs/results/$sweep/*/; do
        mkdir -p "docs/results/runs/$sweep/$(basename "$trial")"
        cp "$trial"/{config.yaml,eval.csv,metrics.csv,summary.json} "docs/results/runs/$sweep/$(basename "$trial")/"
    done
    cp runs/results/$sweep/sweep.json docs/results/runs/$sweep/
done
R=docs/results/runs
preflow report $R/cube-single --out docs/results/cube-single --json docs/results/cube-single.json
preflow report $R/ablation-cube-single $R/cube-single/env=cube-single-task1__seed=* \
    $R/ablation-cube-double --out docs/results/ablation --json docs/results/ablation.json
preflow report $R/qam-cube-single $R/cube-single/env=cube-single-task1__seed=* \
    --out docs/results/qam --json docs/results/qam.json
