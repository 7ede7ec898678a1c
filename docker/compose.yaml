# One container per node plus the recorder, all on one ROS domain (DESIGN §2, §3).
#
#   docker build -f docker/Dockerfile -t crosshead .
#   docker compose -f docker/compose.yaml up
#
# Host networking and IPC let Fast DDS discover and use shared memory between the
# containers as between processes. The parameters file is the bringup's; the bag lands in
# ./runs/compose on the host. Stop with Ctrl-C: the recorder closes the bag on SIGINT.
x-node: &node
  image: crosshead
  network_mode: host
  ipc: host
  environment:
    ROS_DOMAIN_ID: "${ROS_DOMAIN_ID:-42}"
    ROS_AUTOMATIC_DISCOVERY_RANGE: LOCALHOST
  stop_signal: SIGINT
  stop_grace_period: 20s

services:
  recorder:
    <<: *node
    volumes: ["../runs:/runs"]
    command: >-
      ros2 run crosshead_bringup recorder_node --ros-args -r __ns:=/crosshead
      --params-file /ws/ros_ws/install/crosshead_bringup/share/crosshead_bringup/params/crosshead.yaml
      -p output:=/runs/compose/bag
  calibration:
    <<: *node
    volumes: ["../runs:/runs"]
    command: >-
      ros2 run crosshead_calibration calibration_node --ros-args -r __ns:=/crosshead
      --params-file /ws/ros_ws/install/crosshead_bringup/share/crosshead_bringup/params/crosshead.yaml
  planner:
    <<: *node
    command: >-
      ros2 run crosshead_planner planner_node --ros-args -r __ns:=/crosshead
      --params-file /ws/ros_ws/install/crosshead_bringup/share/crosshead_bringup/params/crosshead.yaml
  controller:
    <<: *node
    command: >-
      ros2 run crosshead_controller controller_node --ros-args -r __ns:=/crosshead
      --params-file /ws/ros_ws/install/crosshead_bringup/share/crosshead_bringup/params/crosshead.yaml
  sim:
    <<: *node
    depends_on: [recorder, calibration, planner, controller]
    command: >-
      ros2 run crosshead_sim sim_node --ros-args -r __ns:=/crosshead
      --params-file /ws/ros_ws/install/crosshead_bringup/share/crosshead_bringup/params/crosshead.yaml
