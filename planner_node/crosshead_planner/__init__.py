"""The planner: paths of lines and arcs, jerk-limited time laws, feasibility checks.

The robot comes from its mechanism (``crosshead_model.mechanism``): the Crosshead (x, y,
psi) or the Delta 3-PRS (x, y, z). Plain Python (no rclpy outside ``planner_node``):

- :mod:`.segments`: line and arc segments, profiles of the third task coordinate (psi or
  z: blends, sines, ramps), the arc-length path, a builder.
- :mod:`.path_file`: YAML path files with errors naming line and field.
- :mod:`.time_law`: the jerk-limited time law within speed, acceleration and third-coordinate limits.
- :mod:`.feasibility`: reachability with the mechanism's margin figures, nominal drive efforts.
- :mod:`.scenarios`: the presets of DESIGN §9 (Crosshead) and of the Delta 3-PRS.
- :mod:`.planner`: :func:`plan_path`, :func:`plan_continuation`, :func:`waypoint_path`.
- :mod:`.messages`: path_request -> waypoints, with every check that can refuse one.
- :mod:`.parameters`: the node's parameter table and the checks of its values.
- :mod:`.planner_node`: the ROS 2 node (executable ``planner_node``).
"""
