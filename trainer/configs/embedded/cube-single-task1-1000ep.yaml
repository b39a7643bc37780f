# The next embedded cube-single task1 policy, in training (issue: a shipped controller that works).
# Versus cube-single-task1.yaml: 1000 generated episodes instead of 400, the paper's 10 critics instead
# of 4, bf16 compute with the exact (erf) GELU for ~1.9x the gradient steps per hour (docs/bench/),
# policy snapshots every 10k steps so the checkpoint is chosen on validation seeds. Rerun with:
#   preflow data generate --domain cube-single --episodes 1000 --seed 0 --out data/cube-single-1000
#   preflow train --config trainer/configs/embedded/cube-single-task1-1000ep.yaml \
#       --dataset-path data/cube-single-1000/cube-single-play-v0.npz --out runs/cube-single-1000ep
env: cube-single-play-singletask-task1-v0
steps: 400000
batch_size: 256
eval_interval: 10000
eval_episodes: 20    # training evaluations use seeds 10000+ (validation); tests use other seeds
log_interval: 500
save_interval: 2500
snapshot_interval: 10000
threads: 1  # one thread: with other work on the 2 cores, 2 OpenMP threads stall at every barrier
seed: 0
agent:
  hidden: [256, 256, 256]
  activation: gelu
  precision: bf16
  num_critics: 10
  flow_steps: 10
  horizon: 5
  discount: 0.99
  rho: 0.5
  kappa: 0.5
  refinement: flow
  delta: 0.1
  auto_tau: true
  tau: 10.0
  dispersion_target: 1.5
  num_proposals: 8
  selection: argmax
  lr: 0.0003
  target_ema: 0.005
  grad_clip: 1.0
  clip_per_module: true
