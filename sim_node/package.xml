<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>crosshead_sim</name>
  <version>0.1.0</version>
  <description>The simulated Crosshead plant (true robot with its imperfections), its integrator, the drive backend interface and the sim node.</description>
  <maintainer email="maintainers@crosshead.invalid">Crosshead suite maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>crosshead_model</exec_depend>
  <exec_depend>crosshead_ros</exec_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-can</exec_depend>
  <exec_depend>python3-canopen</exec_depend>
  <!-- Python packages without a rosdep key (osqp, numba, mcap, rosbags) come from
       the repository requirements.txt through pip. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
