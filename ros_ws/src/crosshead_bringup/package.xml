<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>crosshead_bringup</name>
  <version>0.1.0</version>
  <description>Composition root of the Crosshead suite: launch files, parameters, the bag recorder, the crosshead CLI and the run report.</description>
  <maintainer email="maintainers@crosshead.invalid">Crosshead suite maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>crosshead_model</exec_depend>
  <exec_depend>crosshead_ros</exec_depend>
  <exec_depend>crosshead_sim</exec_depend>
  <exec_depend>crosshead_planner</exec_depend>
  <exec_depend>crosshead_controller</exec_depend>
  <exec_depend>crosshead_calibration</exec_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>launch_xml</exec_depend>
  <exec_depend>ament_index_python</exec_depend>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- Python packages without a rosdep key (osqp, numba, mcap, rosbags, dask and
       distributed for crosshead sweep) come from the repository requirements.txt through pip. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
