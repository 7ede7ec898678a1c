# Parameters of planner_node (ros2 run crosshead_planner planner_node --ros-args --params-file ...).
# 0 for a limit, laps, torque_fraction or knot_period means "the scenario's value" (or Ts).
planner_node:
  ros__parameters:
    scenario: stadium          # "" = the mechanism's default preset (stadium for the Crosshead)
    path_file: ""
    start_time: 0.5
    period: 0.002
    knot_period: 0.0
    laps: 0
    torque_fraction: 0.0
    v_max: 0.0
    a_max: 0.0
    j_max: 0.0
    omega_max: 0.0
    alpha_max: 0.0
    blend_radius: 0.02
    # one threshold per margin figure of the robot's mechanism; these are the Crosshead's
    # (the Delta 3-PRS has bar_margin 0.2 and inverse_condition 0.15)
    leg_margin: 0.2
    platform_margin: 0.15
    inverse_condition: 0.15
    max_waypoints: 100         # most poses of a path_request
    max_knots: 200000          # most knots of a plan (400 s at 2 ms)
    retime_on_fault: true      # after a drive torque fault, re-time the rest for the drives left
    fault_lead: 0.04           # from the state that showed the fault to the re-timed start [s]
    fault_torque_fraction: 0.8 # share of the limits the re-timed rest may use
    controller_name: controller_node
    geometry_apply_time: 0.0   # given by the calibration node with a geometry; plans use a new geometry at once
    robot_file: ""             # a robot YAML names its mechanism; "" = the default robot of `mechanism`
    mechanism: ""              # "" = the robot file's (the Crosshead without a file)
