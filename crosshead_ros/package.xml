<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>crosshead_ros</name>
  <version>0.1.0</version>
  <description>The node plumbing every Crosshead node shares: parameter declaration and checks, diagnostics, throttled warnings, QoS profiles, message conversions (also used by the bag reader), the managed-node (lifecycle) frame and one main with one set of exit codes. Depends on rclpy; holds no node.</description>
  <maintainer email="maintainers@crosshead.invalid">Crosshead suite maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>crosshead_model</exec_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>

  <exec_depend>python3-numpy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
