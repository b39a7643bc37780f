"""The ROS interface the policy node and the simulated robot both speak: topic names and QoS (`topics`),
message conversions and input validation (`conversions`), observation and action labels (`labels`),
parameter tables (`params`), spinning and clean shutdown (`spin`) and the callback guard (`guard`).

May import: the trainer (env names). Imported by both nodes, the bags and the views; it imports no other
part of preflow_ros, so `sim_bridge` depends on this interface and not on the policy's package."""
