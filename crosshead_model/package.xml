<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>crosshead_model</name>
  <version>0.1.0</version>
  <description>Geometry of the Crosshead planar parallel robot and its YAML, kinematics, dynamics, redundancy resolution and workspace analysis. Plain Python, no rclpy.</description>
  <maintainer email="maintainers@crosshead.invalid">Crosshead suite maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- Python packages without a rosdep key (osqp, numba, mcap, rosbags) come from
       the repository requirements.txt through pip. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
