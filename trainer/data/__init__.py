"""Data the trainer learns from: OGBench play datasets regenerated with the scripted oracles (`generate`, behind
`preflow data generate`), loading, relabelling and chunk sampling of those `.npz` files (`dataset`), and chunk
transitions from recorded episodes with a sampler over them and their union with a dataset (`episodes`; bags
become these in preflow_ros/bags/transitions.py).

May import: the rest of the trainer (not its studies, not the ROS side)."""
