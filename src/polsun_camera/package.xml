<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>polsun_camera</name>
  <version>0.1.0</version>
  <description>A division-of-focal-plane polarization camera as a polsun head: raw mosaics (image_raw, camera_info) to AoLP and DoLP images and per-block polarization measurements; a simulated camera; offline processing of recordings.</description>
  <maintainer email="polsun@example.com">polsun developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>polsun_msgs</exec_depend>
  <exec_depend>polsun_core</exec_depend>
  <exec_depend>polsun_common</exec_depend>
  <exec_depend>polsun_estimator</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- the mask image (PNG); pillow comes with matplotlib on the pip path -->
  <exec_depend>python3-pil</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
