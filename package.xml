<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>preflow_ros</name>
  <version>0.1.0</version>
  <description>PReFlow controller for ROS 2: trainer, MuJoCo/OGBench sim bridge, policy node publishing action chunks, MCAP episode logging and Rerun views.</description>
  <maintainer email="preflow-ros@example.org">preflow_ros developers</maintainer>
  <license>Apache-2.0</license>
  <author email="preflow-ros@example.org">preflow_ros developers</author>

  <!-- every ROS package the code imports (tests/test_ros_install.py checks this list against the imports) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- torch, mujoco, ogbench, mcap, rerun-sdk, safetensors come from PyPI (setup.py install_requires) -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
