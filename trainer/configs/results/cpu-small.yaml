# The CPU budget behind docs/results.md: the paper's method, losses, chunking and per-domain
# hyperparameters (the domain YAML is applied first), with everything that costs compute cut down
# so that ~30 runs fit in about two hours of a 2-core machine.
#   paper: 1M offline steps, 500K online env steps, 4 x 512 networks, 10 critics, 50 eval episodes
#   here:  5K offline steps, 3K online env steps (500 warm-up), 2 x 256, 2 critics, 20 eval episodes
steps: 5000
online_steps: 3000
online_warmup: 500
batch_size: 256
eval_interval: 5000
eval_episodes: 20
log_interval: 250
save_interval: 1000
threads: 1  # one thread per trial; the sweep runs one trial per core
agent:
  hidden: [256, 256]
  num_critics: 2
  num_proposals: 1  # K = 1: at this budget the critic is too weak to rank proposals (README, embedded policy)
