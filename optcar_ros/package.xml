<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>optcar_ros</name>
  <version>0.1.0</version>
  <description>OptCar ROS 2 nodes: thin rclpy wrappers that convert messages and call optcar_core.</description>
  <maintainer email="maintainers@optcar.dev">OptCar maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key is a ROS package of the Jazzy distribution or a rosdep key of ros/rosdistro. Each import
       of the package (nodes and launch files) maps to one of them in tests/core/test_packaging.py. -->
  <build_depend>python3-setuptools</build_depend>

  <exec_depend>optcar_core</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- launch/*_launch.py -->
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- not imported: tools the docs use on the car. ros2bag reads and plays the recorder's bags,
       diagnostic_aggregator runs config/diagnostic_aggregator.yaml. -->
  <exec_depend>ros2bag</exec_depend>
  <exec_depend>rosbag2_storage_mcap</exec_depend>
  <exec_depend>diagnostic_aggregator</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
