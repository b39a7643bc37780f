"""Episode bags: the MCAP layout (`layout`), writing (`writer`, `recording` for the node's routing of
messages to episodes), reading (`raw`, `reader`), publishing them again (`player`), the ros2msg schemas
(`ros2msg`), and learning from them: bags -> chunk transitions (`transitions`) -> `preflow finetune`
(`finetune`).

May import: the interface and the trainer. Not the nodes, the views, the graph tools or the benchmarks."""
