# A generic 7-DoF arm with an effector pose topic (worked example, docs/ros.md#on-your-robot): a policy trained on
# a 22-value observation of joint positions and velocities, the tool pose, the gripper's width and a two-pad
# tactile array. Topic and joint names are the Franka ROS 2 stack's; remap or rename them for another arm.
#
#   policy_node --ros-args -p checkpoint:=runs/my_arm/checkpoint \
#       -p observation_spec:=config/observation_specs/arm7_effector_pose.yaml -p command_interface:=twist \
#       -p command_frame:=fr3_link0 -r command/twist:=/servo_node/delta_twist_cmds
#
# Each entry appends its values in order: value = (field - offset) * scale.
observation:
  # 7 joint positions and 7 velocities from the driver's joint_states (names, not positions, pick them)
  - {topic: joint_states, type: sensor_msgs/msg/JointState, field: position,
     joints: [fr3_joint1, fr3_joint2, fr3_joint3, fr3_joint4, fr3_joint5, fr3_joint6, fr3_joint7]}
  - {topic: joint_states, type: sensor_msgs/msg/JointState, field: velocity,
     joints: [fr3_joint1, fr3_joint2, fr3_joint3, fr3_joint4, fr3_joint5, fr3_joint6, fr3_joint7]}
  # the tool pose in the base frame, centred on the workspace and scaled as the policy was trained
  - {topic: franka_robot_state_broadcaster/current_pose, type: geometry_msgs/msg/PoseStamped,
     fields: [position.x, position.y, position.z], offset: [0.5, 0.0, 0.2], scale: 10.0}
  - {topic: franka_robot_state_broadcaster/current_pose, type: geometry_msgs/msg/PoseStamped,
     fields: [yaw_cos, yaw_sin]}
  # the gripper's width: the finger joint's position (metres per finger) scaled to an opening of 0..1
  - {topic: franka_gripper/joint_states, type: sensor_msgs/msg/JointState, field: position,
     joints: [fr3_finger_joint1], scale: 25.0}
  # two tactile pads from an unstamped array: aged by arrival on the node's clock
  - {topic: tactile/pressure, type: std_msgs/msg/Float64MultiArray, slice: [0, 2], scale: 0.1}
# the pose interface moves this pose (in its own frame)
effector_pose: franka_robot_state_broadcaster/current_pose
# twist / pose: metres, metres, metres, radians and gripper openings per unit of action
action_scale: [0.02, 0.02, 0.02, 0.2, 1.0]
# the joint_trajectory interface, for a policy whose 7 actions are joint moves: action i -> joints[i]
joint_command:
  topic: joint_states
  joints: [fr3_joint1, fr3_joint2, fr3_joint3, fr3_joint4, fr3_joint5, fr3_joint6, fr3_joint7]
  scale: 0.05          # radians per unit of action
  relative: true       # target = current position + the scaled actions so far
