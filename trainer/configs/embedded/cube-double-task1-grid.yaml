# The equal-budget comparison on cube-double task1: every method on the same generated dataset, the same
# networks, offline steps, online env steps and validation seeds (cube-double-task1.yaml); seed outermost,
# so a sweep with fewer workers than trials finishes one seed of every method first.
#   preflow sweep --grid-file trainer/configs/embedded/cube-double-task1-grid.yaml --workers 2 \
#       --set config=$PWD/trainer/configs/embedded/cube-double-task1.yaml \
#       --set dataset_path=$PWD/data/cube-double-1000/cube-double-play-v0.npz --out runs/cube-double
grid:
  seed: [0, 1]
  method: [preflow, qam, editor]
base:
  config: trainer/configs/embedded/cube-double-task1.yaml
# Each baseline keeps its own published settings (docs/qam-reference.md §7-8): one action per decision
# (no best-of-K selection: that is PReFlow's mechanism) and QAM's squared TD loss (kappa 0.5); kappa 0.7
# and K = 8 are PReFlow's c2 settings (the recipe's). QAM's inv_temp 1 and FEdit's edit scale 0.2 are
# the method presets' defaults.
per_value:
  method:
    qam: {agent.num_proposals: 1, agent.kappa: 0.5}
    editor: {agent.num_proposals: 1, agent.kappa: 0.5}
