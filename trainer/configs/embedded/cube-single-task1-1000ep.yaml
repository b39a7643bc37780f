# The embedded cube-single task1 policy (trainer/policies/cube-single-task1): offline, then online.
# Versus cube-single-task1.yaml (the 400-episode recipe it replaced): 1000 generated episodes, the paper's
# 10 critics, bf16 compute where the CPU has it (precision: auto) with the exact (erf) GELU (~1.9x the gradient steps per hour, docs/bench/),
# and online fine-tuning with half of every batch from the online transitions (RLPD's symmetric
# sampling) at one update per two env steps. docs/trainer.md has the wall times and the learning curve.
#   preflow data generate --domain cube-single --episodes 1000 --seed 0 --out data/cube-single-1000
#   preflow train --config trainer/configs/embedded/cube-single-task1-1000ep.yaml \
#       --dataset-path data/cube-single-1000/cube-single-play-v0.npz --out runs/cube-online
#   preflow select --run runs/cube-online --min-step 51500 --episodes 100 --export runs/cube-online/shipped
env: cube-single-play-singletask-task1-v0
steps: 42500          # offline gradient steps
online_steps: 40000   # then online env steps
online_warmup: 2000
utd: 0.5
online_share: 0.5
batch_size: 256
eval_interval: 5000   # gradient steps offline, env steps online
eval_episodes: 20    # training evaluations use seeds 10000+ (validation); tests use other seeds
log_interval: 500
save_interval: 2500
snapshot_interval: 5000
threads: 1  # one thread: with other work on the 2 cores, 2 OpenMP threads stall at every barrier
seed: 0
agent:
  hidden: [256, 256, 256]
  activation: gelu
  precision: auto  # bf16 where the CPU has bf16 kernels (AMX, AVX512-BF16), else fp32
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
