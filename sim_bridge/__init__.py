"""The simulated robot: an OGBench single-task env as a ROS 2 node. Seeded episodes, chunk execution and the
sim clock without ROS (`episode`), which chunk is accepted and which action runs at each real-time tick
(`schedule`; the real-time rule itself is trainer/execution.py's), and the node (`node`, lockstep or real time).

May import: the interface it speaks (`preflow_ros.interface`) and the trainer, not the policy's package."""
