# Written by preflow screen: the comparison rerun of the chosen configurations
grid:
  seed:
  - 0
  - 1
  method:
  - editor
  - preflow
per_value:
  method:
    editor:
      agent.action_noise: 1.0
      agent.edit_scale: 0.2
      agent.kappa: 0.5
      agent.num_proposals: 8
    preflow:
      agent.action_noise: 0.0
      agent.kappa: 0.7
      agent.num_proposals: 1
      agent.tau: 3.0
screened:
  editor:
    run: /root/preflow-runs/cube-double-screen/fedit-recipe
    score: 0.19
    seed: 0
  preflow:
    run: /root/preflow-runs/cube-double-screen/preflow-noise0
    score: 0.1
    seed: 0
