<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>itrs_ros</name>
  <version>0.1.0</version>
  <description>Iterative Training with Rejection Sampling (ITRS) for a truck-unloading robot: a PyBullet trailer simulator node, perception, an optimal-decision-tree policy node, the ITRS trainer that simulates only the actions Non-Uniform Successive Elimination selects, and an episode recorder.</description>
  <maintainer email="itrs@example.com">ITRS maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key resolves on ubuntu:noble for jazzy, so rosdep install (README) brings
       what the code imports; test/core/test_package_manifest.py keeps this list equal
       to the imports. -->
  <depend>itrs_msgs</depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>action_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <!-- launch/graph.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <!-- pip keys: neither has a distribution package -->
  <exec_depend>python3-pybullet-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <!-- Foxglove's MCAP reader: the bag tests decode as Foxglove does (pip key) -->
  <test_depend>mcap-ros2-support</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
