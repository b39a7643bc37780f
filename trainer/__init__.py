"""The method, and everything a training or an evaluation needs, in PyTorch, with no ROS.

- methods: one agent file per method in `agents/` (`preflow`, `qam`, `editor`; shared losses in `base`), each
  method's knobs in `agents/knobs.py`, the registry of method names and `--method` presets in `agents/__init__`;
- the math and the networks: flows and the committed-prefix inpainting (`flows`), refinements (`refinement`),
  networks (`networks`), the Gaussian editor of QAM-E and FEdit (`gaussian_editor`), precision and kernels
  (`precision`, `machine`), devices (`device`);
- training: the update step (`update`), training from any sampler (`train`), datasets (`data/`), typed configs and
  their YAML defaults (`config`, `configs/`), a run's config from a call or the command line (`run_config`);
- acting and measuring: the deployable policy (`policy`), chunks stepped through an env (`rollout`), evaluation
  (`evaluation`), execution under inference delay (`execution`), the 95% intervals (`intervals`);
- files: checkpoints and the shipped policies (`checkpoint`, `policies/`), atomic writes (`atomic`);
- the command line: error types (`errors`), how a command runs (`command_runner`), the `preflow` table
  (`cli`), the trainer's commands (`commands/`); studies beside the method in `studies/`.

May import: the trainer only. The algorithm never imports a study (`studies/`) and nothing here imports the ROS
side (`preflow_ros`, `sim_bridge`), so `preflow train` runs without ROS (tests/test_architecture.py).
"""
