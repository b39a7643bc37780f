# Issue 32's rerun of the equal-budget comparison on cube-double task1: each method at the setting its offline
# screen chose on validation seeds 10000+ (docs/results/cube-double/screen/screen.md; four trials per method, 50k
# offline steps each), 2 seeds, the recipe's 50k offline steps + 50k online env steps, data, networks and test
# seeds (cube-double-task1.yaml). `preflow screen --rerun-grid` wrote the same settings into
# docs/results/cube-double/rerun/grid.yaml, the file the rerun ran (tests/test_sweep_report.py keeps the two equal).
#   preflow sweep --grid-file trainer/configs/embedded/cube-double-task1-rerun-grid.yaml --workers 2 \
#       --set config=$PWD/trainer/configs/embedded/cube-double-task1.yaml \
#       --set dataset_path=$PWD/data/cube-double-1000/cube-double-play-v0.npz --out runs/cube-double-rerun
# (scripts/cube_double_rerun.sh runs it from the screen's own trials: seed 0 of each method resumes from its
# chosen screening trial's offline end.)
grid:
  seed: [0, 1]
  method: [editor, preflow]
base:
  config: trainer/configs/embedded/cube-double-task1.yaml
per_value:
  method:
    # PReFlow departs from the paper's c2 table in two settings: the refinement starts from the proposal itself
    # (y0 = a, action_noise 0, in its TD targets and when acting; the paper: a + delta * noise) and it acts on one
    # proposal (K = 1; the paper: 8). tau 3 and kappa 0.7 are c2's. Screened against it: the recipe, kappa 0.5, tau 10.
    preflow: {agent.action_noise: 0.0, agent.kappa: 0.7, agent.num_proposals: 1, agent.tau: 3.0}
    # FEdit's own settings (QAM's code: kappa 0.5, edit scale 0.2), acting at K = 8 as QAM's best_of_n (every
    # proposal edited, the best edited chunk by Q). Screened against it: kappa 0.7, edit scale 0.4 and 0.1.
    editor: {agent.action_noise: 1.0, agent.edit_scale: 0.2, agent.kappa: 0.5, agent.num_proposals: 8}
