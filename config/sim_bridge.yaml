# sim_bridge parameters (defaults; mirrors PARAMS in sim_bridge/node.py).
# sim_bridge --ros-args --params-file config/sim_bridge.yaml
/**:
  ros__parameters:
    # OGBench single-task env id (short forms like cube-single-task2 work)
    env: "cube-single-play-singletask-task1-v0"
    # lockstep waits for each chunk (deterministic); realtime steps at the control rate (lockstep, realtime)
    mode: "lockstep"
    # base seed: episode i resets the env with seed + i, as trainer.evaluation does
    seed: 0
    # episodes to run by auto-reset (0 = no limit); ~/reset always starts one
    episodes: 0
    # start the next episode when one ends, else wait for ~/reset
    auto_reset: true
    # start episode 0 only once a policy subscribes to observation and publishes action_chunk
    wait_for_policy: true
    # seconds without an answer before the observation is published again
    resend_timeout: 1.0
    # the same, once chunks were rejected since the observation went out (a flood may have pushed the answer out of the queue)
    flood_resend_timeout: 0.1
    # realtime: publish the next observation when this many points are left to run
    request_lead: 0
    # longest chunk accepted; longer ones are rejected
    max_chunk_points: 64
    # what drives the arm: chunk (action_chunk, JointTrajectory) or twist (command/twist TwistStamped + command/gripper per control tick) (chunk, twist)
    command_interface: "chunk"
    # frame of the published poses and of the twists accepted (OGBench's world: the robot base at the origin)
    frame_id: "world"
    # publish the sim time on /clock (nodes with use_sim_time follow it)
    publish_clock: true
    # seconds between diagnostics messages
    diagnostics_period: 1.0
