<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>polsun_common</name>
  <version>0.1.0</version>
  <description>The rclpy side shared by the polsun nodes: the head-geometry parameters, clean start-up and shutdown, time conversions and diagnostics helpers.</description>
  <maintainer email="polsun@example.com">polsun developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>polsun_core</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- rosbags (bags.py) is not in rosdep; installed from PyPI by scripts/bootstrap.sh -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
