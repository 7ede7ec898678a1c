<?xml version="1.0"?>
<!-- The whole Crosshead suite in namespace /crosshead, in lockstep on sim time, recorded to a
     bag (DESIGN §2, §3). For machines with the ROS 2 launch system:

       ros2 launch crosshead_bringup crosshead.launch.xml scenario:=stadium strategy:=idc bag:=/tmp/run1
       ros2 launch crosshead_bringup crosshead.launch.xml mechanism:=delta_3prs scenario:=delta_helix \
           strategy:=pd_computed_torque

     Without it, `crosshead run` starts the same nodes with the same parameters file. -->
<launch>
  <arg name="mechanism" default="crosshead" description="the robot: crosshead or delta_3prs (its default robot and plant)"/>
  <arg name="scenario" default="stadium" description="planner preset (DESIGN §9) of that robot"/>
  <arg name="strategy" default="idc" description="controller strategy"/>
  <arg name="period" default="0.002" description="control period Ts [s]"/>
  <arg name="seed" default="1" description="seed of the plant's deviations"/>
  <arg name="duration" default="0.0" description="sim time to run [s]; 0 = until stopped"/>
  <arg name="bag" default="crosshead_bag" description="bag directory the recorder writes"/>
  <arg name="params" default="$(find-pkg-share crosshead_bringup)/params/crosshead.yaml"
       description="parameters file of every node"/>

  <group>
    <push-ros-namespace namespace="crosshead"/>

    <node pkg="crosshead_bringup" exec="recorder_node" name="recorder_node" output="screen">
      <param from="$(var params)"/>
      <param name="output" value="$(var bag)"/>
    </node>

    <node pkg="crosshead_calibration" exec="calibration_node" name="calibration_node" output="screen">
      <param from="$(var params)"/>
      <param name="mechanism" value="$(var mechanism)"/>
    </node>

    <node pkg="crosshead_planner" exec="planner_node" name="planner_node" output="screen">
      <param from="$(var params)"/>
      <param name="scenario" value="$(var scenario)"/>
      <param name="period" value="$(var period)"/>
      <param name="mechanism" value="$(var mechanism)"/>
    </node>

    <node pkg="crosshead_controller" exec="controller_node" name="controller_node" output="screen">
      <param from="$(var params)"/>
      <param name="strategy" value="$(var strategy)"/>
      <param name="period" value="$(var period)"/>
      <param name="mechanism" value="$(var mechanism)"/>
    </node>

    <node pkg="crosshead_sim" exec="sim_node" name="sim_node" output="screen">
      <param from="$(var params)"/>
      <param name="period" value="$(var period)"/>
      <param name="seed" value="$(var seed)"/>
      <param name="duration" value="$(var duration)"/>
      <param name="mechanism" value="$(var mechanism)"/>
    </node>
  </group>
</launch>
