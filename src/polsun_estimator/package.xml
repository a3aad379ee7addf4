<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>polsun_estimator</name>
  <version>0.1.0</version>
  <description>Estimator of polsun: voltages to maximum-polarization directions and a least-squares sun vector with its covariance.</description>
  <maintainer email="polsun@example.com">polsun developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>polsun_msgs</exec_depend>
  <exec_depend>polsun_core</exec_depend>
  <exec_depend>polsun_common</exec_depend>
  <exec_depend>polsun_driver</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- the launch files (launch/) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
