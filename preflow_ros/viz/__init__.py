"""Seeing what the policy does: the Rerun layout (`rerun_view`) and its logging (`rerun_viz`), the MuJoCo
scene geometry (`mujoco_scene`), a decision as gripper paths (`decision_paths`, shared by Rerun and the
RViz/Foxglove markers of `markers`).

May import: the interface and the trainer. Not the nodes, the bags, the graph tools or the benchmarks."""
