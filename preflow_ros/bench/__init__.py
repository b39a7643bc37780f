"""Measurements of the ROS runtime, not tests: decision latency and lockstep throughput (`latency`), load
and chunk floods (`reliability`), the watchdog's time to a hold (`watchdog`). Results in docs/bench/.

May import: anything."""
