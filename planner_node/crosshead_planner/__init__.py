"""Crosshead planner: paths of lines and arcs, jerk-limited time laws, feasibility checks.

Plain Python (no rclpy outside ``planner_node``):

- :mod:`.segments`: line and arc segments, psi profiles, the arc-length path, a builder.
- :mod:`.path_file`: YAML path files with errors naming line and field.
- :mod:`.time_law`: the jerk-limited time law within speed, acceleration and angular limits.
- :mod:`.feasibility`: reachability with singularity margins, nominal torques.
- :mod:`.scenarios`: the presets of DESIGN §9.
- :mod:`.planner`: :func:`plan_path`, :func:`plan_continuation`, :func:`waypoint_path`.
- :mod:`.messages`: path_request -> waypoints, with every check that can refuse one.
- :mod:`.parameters`: the node's parameter table and the checks of its values.
- :mod:`.planner_node`: the ROS 2 node (executable ``planner_node``).
"""
