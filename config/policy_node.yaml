# policy_node parameters (defaults; mirrors PARAMS in preflow_ros/policy_node.py).
# policy_node --ros-args --params-file config/policy_node.yaml
/**:
  ros__parameters:
    # a shipped policy's name (preflow eval --list-policies) or a checkpoint directory; '' = the embedded default policy
    checkpoint: ""
    # K behavior proposals per decision; 0 = the checkpoint's
    num_proposals: 0
    # refinement scale override; negative = the checkpoint's
    delta: -1.0
    # proposal selection; '' = the checkpoint's ('', argmax, softmax, uniform)
    selection: ""
    # noise seed used until an episode start event reseeds the policy
    seed: 0
    # torch device (cpu, cuda, cuda:1, ...)
    device: "cpu"
    # torch intra-op threads; 1 holds up on a shared machine (docs/reliability.md); 0 = torch's default (all cores)
    torch_threads: 1
    # compute precision of decisions (bf16 needs AMX/AVX512-BF16 or a GPU) (fp32, bf16, auto)
    precision: "fp32"
    # directory for one MCAP bag per episode; '' = no recording
    record_dir: ""
    # seconds between bag flushes: the most of an open episode a crash loses
    record_flush_period: 1.0
    # Rerun view of proposals/refinements (off, live, file)
    rerun_mode: "off"
    # rerun_mode file: the .rrd path ('' = <record_dir or .>/preflow.rrd)
    rerun_path: ""
    # reject observations whose labels differ from the policy's (else warn once)
    strict_labels: false
    # seconds between latency log lines
    stats_period: 10.0
    # chunk overlap under inference delay (docs/realtime.md): naive answers each observation as it is; replace / rtc start the chunk with the actions that run while it is computed and continue them (run the bridge with request_lead = d) (naive, replace, rtc)
    execution: "naive"
    # replace/rtc: control steps d from an observation to its chunk's first executable point; 0 = none; -1 = this node's p99 decision latency in steps
    inference_delay: -1
    # publish no sooner than this after an observation arrives: emulates a slower computer for tests and demos (blocks this node's executor meanwhile); 0 = off
    min_decision_ms: 0.0
    # seconds without a fresh observation inside an episode before one hold chunk is sent (watchdog); 0 = off; negative = two chunk lengths (2 h dt: 0.5 s at 20 Hz, h = 5)
    observation_timeout: -1.0
    # seconds: an observation stamped further in the past than this (by the node's clock; use_sim_time follows /clock) is answered with a hold; 0 = off
    max_observation_age: 0.0
    # Motion limits (unset here: a ROS parameter file cannot hold an empty list). One value or one per action dimension:
    # action_lower: [-1.0, -1.0, -1.0, -1.0, -1.0]   # unset = the checkpoint's action bounds
    # action_upper: [1.0, 1.0, 1.0, 1.0, 1.0]        # unset = the checkpoint's action bounds
    # max_action_change: [0.5]                       # bound on |a_k - a_(k-1)|, inside a chunk and across the switch; unset = none
    # where the observation comes from: flat (the whole vector in one JointState on observation, one decision per message), standard (the sim bridge's standard topics) or a spec YAML file (docs/ros.md#on-your-robot): decisions on the node's control clock
    observation_spec: "flat"
    # what a decision is sent as: chunk (JointTrajectory of actions, per decision), twist / pose (TwistStamped / PoseStamped per control tick, gripper on command/gripper), joint_trajectory (absolute joint positions per decision); all but chunk need an observation_spec (chunk, twist, pose, joint_trajectory)
    command_interface: "chunk"
    # frame_id of twist commands (OGBench's actions move the effector in the world frame: the robot base at the origin)
    command_frame: "world"
    # with a spec: seconds a deciding tick waits for every stamped source to reach the tick's time before it decides on the newest it has (lockstep: a simulator's state and clock arrive in either order); 0 = off
    observation_wait: 0.01
    # QoS of any topic, by parameter (docs/ros.md#qos), e.g. a best-effort driver's joint_states read reliably:
    # qos_overrides:
    #   /joint_states:
    #     subscription: {reliability: reliable, depth: 1}
    # publish policy/proposal_markers (visualization_msgs/MarkerArray) per decision
    markers: true
    # frame_id of the markers (OGBench's world frame: the robot base at the origin)
    marker_frame: "world"
    # configure and activate on start (as a lifecycle manager would)
    autostart: true
    # seconds between diagnostics messages (every state)
    diagnostics_period: 1.0
