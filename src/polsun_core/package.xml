<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>polsun_core</name>
  <version>0.1.0</version>
  <description>The science of polsun without ROS: sensor model, mount geometry, sun-vector solvers and covariance, sky models, ephemeris and a simulated sensor head.</description>
  <maintainer email="polsun@example.com">polsun developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <!-- NREL SPA; not in rosdep, installed from PyPI by scripts/bootstrap.sh -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
