# The second shipped policy (trainer/policies/scene-task1): scene task1 ("open": drawer and window), a
# paper domain. Chosen for the budget: the easiest scene task (every method in the paper's table reaches
# >= 93% at 1M steps), so a CPU-sized run can approach it. Same recipe as cube-single-task1-1000ep.yaml
# (offline, then online with half of every batch from the online transitions), with 4 critics
# (throughput) and the scene domain's tau/K (trainer/configs/scene.yaml). Rerun with:
#   preflow data generate --domain scene --episodes 500 --seed 0 --out data/scene-500
#   preflow train --config trainer/configs/embedded/scene-task1.yaml \
#       --dataset-path data/scene-500/scene-play-v0.npz --out runs/scene-online
#   preflow select --run runs/scene-online --min-step 44000 --episodes 100 -K 1,4,8 --export runs/scene-online/shipped
env: scene-play-singletask-task1-v0
steps: 35000          # offline gradient steps
online_steps: 40000   # then online env steps
online_warmup: 2000
utd: 0.5
online_share: 0.5
batch_size: 256
eval_interval: 10000  # gradient steps offline, env steps online
eval_episodes: 20    # validation seeds 10000+
log_interval: 500
save_interval: 2500
snapshot_interval: 10000
threads: 1
seed: 0
agent:
  hidden: [256, 256, 256]
  activation: gelu
  precision: auto  # bf16 where the CPU has bf16 kernels (AMX, AVX512-BF16), else fp32
  num_critics: 4
  flow_steps: 10
  horizon: 5
  discount: 0.99
  rho: 0.5
  kappa: 0.5
  refinement: flow
  delta: 0.1
  auto_tau: true
  tau: 3.0
  dispersion_target: 1.5
  num_proposals: 4
  selection: argmax
  lr: 0.0003
  target_ema: 0.005
  grad_clip: 1.0
  clip_per_module: true
