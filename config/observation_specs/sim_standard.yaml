# The sim bridge through standard topics: OGBench cube-single's 28-value observation (CubeEnv.compute_observation),
# rebuilt bit for bit from what the bridge publishes as a robot (docs/ros.md#on-your-robot). This is what
# `observation_spec: standard` means for cube-single (preflow_ros/interface/observation_spec.py::standard_spec_data
# builds it for any number of cubes; tests/test_observation_spec.py keeps this file equal to it).
#
#   policy_node --ros-args -p observation_spec:=config/observation_specs/sim_standard.yaml \
#       -p command_interface:=twist -p use_sim_time:=true
#
# Each entry appends its values in order: value = (field - offset) * scale. OGBench centres positions on
# (0.425, 0, 0) m and scales them by 10, and scales the gripper opening (0 closed .. 1 open) by 3. yaw_cos and
# yaw_sin are derived from a pose's orientation (the yaw about the frame's z axis), as OGBench derives them.
observation:
  - {topic: joint_states, type: sensor_msgs/msg/JointState, field: position,
     joints: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint, wrist_3_joint]}
  - {topic: joint_states, type: sensor_msgs/msg/JointState, field: velocity,
     joints: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint, wrist_3_joint]}
  - {topic: effector/pose, type: geometry_msgs/msg/PoseStamped, fields: [position.x, position.y, position.z],
     offset: [0.425, 0.0, 0.0], scale: 10.0}
  - {topic: effector/pose, type: geometry_msgs/msg/PoseStamped, fields: [yaw_cos, yaw_sin]}
  # the gripper as one joint: position = opening (0..1), effort = the pad's contact force / 50 N (0..1)
  - {topic: gripper/state, type: sensor_msgs/msg/JointState, field: position, joints: [gripper], scale: 3.0}
  - {topic: gripper/state, type: sensor_msgs/msg/JointState, field: effort, joints: [gripper]}
  - {topic: cube_0/pose, type: geometry_msgs/msg/PoseStamped, fields: [position.x, position.y, position.z],
     offset: [0.425, 0.0, 0.0], scale: 10.0}
  - {topic: cube_0/pose, type: geometry_msgs/msg/PoseStamped,
     fields: [orientation.w, orientation.x, orientation.y, orientation.z]}
  - {topic: cube_0/pose, type: geometry_msgs/msg/PoseStamped, fields: [yaw_cos, yaw_sin]}
# the pose interface moves this pose; twist and pose scale actions by action_scale (OGBench's action_range:
# metres for x, y, z, radians for yaw, openings for the gripper, per unit of action)
effector_pose: effector/pose
action_scale: [0.05, 0.05, 0.05, 0.3, 1.0]
