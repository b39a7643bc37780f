"""Running nodes as processes on a private localhost ROS graph: processes and the leased domain
(`processes`, with the Fast DDS localhost profile), the graph with its observer node (`private_graph`),
and the commands built on it: `preflow demo` (`demo`) and `preflow improve` (`improve`).

May import: anything in preflow_ros but the benchmarks, and the trainer."""
