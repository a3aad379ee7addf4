<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>polsun_driver</name>
  <version>0.1.0</version>
  <description>Driver of the polsun sensor head: reads the log-amplifier voltages over SocketCAN (python-can), from a recorded CAN log or from a simulated head, and publishes them.</description>
  <maintainer email="polsun@example.com">polsun developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>polsun_msgs</exec_depend>
  <exec_depend>polsun_core</exec_depend>
  <exec_depend>polsun_common</exec_depend>
  <exec_depend>python3-can</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- cantools is not in rosdep; installed from PyPI by scripts/bootstrap.sh -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
