# The Crosshead suite on the official ROS 2 Jazzy image (Ubuntu 24.04, Python 3.12).
#
#   docker build -f docker/Dockerfile -t crosshead .          (from the repository root)
#   docker run --rm -v "$PWD/runs:/runs" crosshead            (whole suite, bag in ./runs)
#   docker compose -f docker/compose.yaml up                  (one container per node)
#
# The image brings rclpy and the message packages from apt, for its own Python 3.12; the
# numeric and bag libraries come from PyPI with the versions pinned in requirements.txt
# (the ROS wheels, colcon and setuptools lines of that file are for the venv install and
# are skipped here: apt provides them).
FROM ros:jazzy-ros-base

SHELL ["/bin/bash", "-o", "pipefail", "-c"]
ENV DEBIAN_FRONTEND=noninteractive \
    PIP_BREAK_SYSTEM_PACKAGES=1 \
    PIP_NO_CACHE_DIR=1 \
    OPENBLAS_NUM_THREADS=1

RUN apt-get update \
 && apt-get install -y --no-install-recommends python3-pip python3-colcon-common-extensions \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /ws
COPY requirements.txt /tmp/requirements.txt
# PyPI packages only; the ROS ones come from apt and rosdep.
RUN grep -v -E '^(ros-jazzy-|colcon-|setuptools|#|$)' /tmp/requirements.txt > /tmp/requirements-docker.txt \
 && pip3 install --ignore-installed -r /tmp/requirements-docker.txt

# The workspace: ros_ws/src links the package folders, so copy them to where the links point.
COPY crosshead_model /ws/crosshead_model
COPY sim_node /ws/sim_node
COPY planner_node /ws/planner_node
COPY controller_node /ws/controller_node
COPY calibration_node /ws/calibration_node
COPY ros_ws /ws/ros_ws

RUN apt-get update \
 && rosdep update --rosdistro jazzy \
 && rosdep install --from-paths /ws/ros_ws/src --ignore-src -y --rosdistro jazzy \
      --skip-keys "python3-numba python3-osqp python3-mcap python3-rosbags" \
 && rm -rf /var/lib/apt/lists/*

RUN source /opt/ros/jazzy/setup.bash \
 && cd /ws/ros_ws \
 && colcon build --event-handlers console_direct+

COPY docker/entrypoint.sh /entrypoint.sh
RUN chmod +x /entrypoint.sh
VOLUME /runs
ENTRYPOINT ["/entrypoint.sh"]
# The whole suite on the default scenario, bag and report in /runs. The CLI sits where
# `ros2 run` looks (install/crosshead_bringup/lib/crosshead_bringup), not on PATH.
CMD ["ros2", "run", "crosshead_bringup", "crosshead", "run", "--out", "/runs/latest"]
