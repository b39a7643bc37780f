# The equal-budget comparison on cube-double task1: every method on the same generated dataset, the same
# networks, offline steps, online env steps and validation seeds (cube-double-task1.yaml); seed outermost,
# so a sweep with fewer workers than trials finishes one seed of every method first.
#   preflow sweep --grid-file trainer/configs/embedded/cube-double-task1-grid.yaml --workers 2 \
#       --set dataset_path=data/cube-double-1000/cube-double-play-v0.npz --out runs/cube-double
grid:
  seed: [0, 1]
  method: [preflow, qam, editor]
base:
  config: trainer/configs/embedded/cube-double-task1.yaml
