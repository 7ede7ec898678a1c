#!/usr/bin/env bash
# Source ROS 2 and the suite's workspace, then run the command (default: crosshead run).
set -e
source /opt/ros/jazzy/setup.bash
source /ws/ros_ws/install/setup.bash
exec "$@"
