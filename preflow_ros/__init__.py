"""The ROS 2 side of PReFlow: the policy node (`policy_node`, a lifecycle node over `trainer.policy.Policy`
through `policy_runtime`; motion limits and the watchdog in `safety`, health rules in `node_health`), the
recorder node (`recorder_node`), `preflow replay` (`replay`), the lifecycle client (`lifecycle_client`) and the
`preflow` entry point with the ROS commands (`cli`). Beside them, each in its own room: the interface both nodes
speak (`interface/`), episode bags (`bags/`), Rerun and the markers (`viz/`), nodes on a private graph with
`preflow demo` and `preflow improve` (`graph/`), and measurements of the runtime (`bench/`).

May import (docs/design.md#rooms-and-import-directions): the nodes and replay import `interface/`, `bags/`,
`viz/` and the trainer; `graph/` also the nodes and sim_bridge; `bench/` anything."""
