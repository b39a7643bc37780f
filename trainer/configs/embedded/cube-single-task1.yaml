# The embedded default policy (trainer/default_policy), sized for a 2-core CPU budget.
# Smaller than the paper's networks (3 x 256 instead of 4 x 512, 4 critics instead of 10);
# the method, losses and chunking are the paper's. Rerun with:
#   preflow train --config trainer/configs/embedded/cube-single-task1.yaml \
#       --dataset-path data/cube-single-400/cube-single-play-v0.npz --out runs/embedded
env: cube-single-play-singletask-task1-v0
steps: 60000
batch_size: 256
eval_interval: 5000
eval_episodes: 20
log_interval: 500
save_interval: 2500
threads: 1  # one thread: with other work on the 2 cores, 2 OpenMP threads stall at every barrier
seed: 0
agent:
  hidden: [256, 256, 256]
  num_critics: 4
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
