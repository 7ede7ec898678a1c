# Parameters of controller_node (crosshead_controller/parameters.py has the full table with
# descriptions and ranges). geometry.* come from robot_file unless set here; the calibration
# node sets them at run time with one atomic set_parameters call.
# Usage: ros2 run crosshead_controller controller_node --ros-args --params-file controller.yaml
/**:
  ros__parameters:
    # control strategy, one of gpc, idc, pd_computed_torque, pid_cartesian, pid_joint, pid_joint_projected, smc
    strategy: idc
    # redundancy resolution of centralized strategies: min_norm, antibacklash, min_peak, preload
    redundancy: min_norm
    # control period Ts [s] (the sim's period)
    period: 0.002
    # drive torque limit [N m]; 0 = the robot file's
    torque_limit: 0.0
    # antibacklash sign pattern, 4 entries of +1/-1 (also orients the preload)
    antibacklash_sign: [1.0, -1.0, 1.0, -1.0]
    # antibacklash minimum |u_i| [N m]
    antibacklash_min: 0.5
    # torque along the null space under redundancy=preload [N m]
    preload: 0.0
    # decay time of the bumpless-transfer offset after a switch or geometry swap [s]
    bumpless_time: 0.05
    # rates (least squares on the drive rates) or differenced (filtered FK differences)
    velocity_source: rates
    # low-pass time constant of differenced velocity [s]
    velocity_filter_time: 0.004
    # soft workspace limits, lower [x m, y m, psi rad]: references beyond are clamped
    workspace_lower: [-0.12, -0.12, -0.6]
    # soft workspace limits, upper [x m, y m, psi rad]
    workspace_upper: [0.12, 0.12, 0.6]
    # 1: detect, isolate and accommodate one drive or encoder fault from what the drives report (crosshead_controller.fault_monitor); 0: off; 0 or 1
    fault_detection: 1.0
    # robot YAML the controller believes in (it names its mechanism); empty = the default robot of mechanism
    robot_file: ''
    # the robot's mechanism (crosshead, delta_3prs); empty = the robot file's, or the Crosshead
    mechanism: ''
    # also publish effort_controller/commands (Float64MultiArray; free-run with ros2_control)
    publish_effort_commands: false
    # wall time without joint_states after which the node says so and sends zero torque on effort_controller/commands [s]
    state_timeout: 0.1
    # joint_states kept until taken (free-run: 2, the newest only); read-only
    state_queue_depth: 10
    # /diagnostics period, wall time [s]
    diagnostics_period: 1.0
    # steps the compute-time percentiles cover
    compute_window: 1000
    # least wall time between two warnings of one kind [s]
    warn_period: 2.0
    # most points a trajectory message may have; a longer one is refused unread
    max_trajectory_points: 200000
    # a joint state stamped more than this after the last answered one is refused [s sim time]
    max_state_gap: 1.0
    # sim time at which geometry.* set in the same atomic call are swapped in [s]; 0 = at the next step
    geometry_apply_time: 0.0
    # prediction horizon N [steps]; range [1, 60]
    gains.gpc.horizon: 10.0
    # prediction step as a multiple of Ts; range [1, 20]
    gains.gpc.prediction_multiple: 5.0
    # input penalty lambda, relative to sigma_max(G)^2 (or paper units); range [0, inf]
    gains.gpc.penalty: 1.0e-05
    # 1: penalties in the paper's absolute units (m^2 per (N m)^2); range [0, 1]
    gains.gpc.paper_units: 0.0
    # weight of torque increments, same units as penalty; range [0, inf]
    gains.gpc.increment_penalty: 0.0
    # weights of the x, y, psi errors (3 entries); range [1e-09, inf]
    gains.gpc.output_weights: [1.0, 1.0, 1.0]
    # 1: torque limits by QP (OSQP); 0: clip the optimum; range [0, 1]
    gains.gpc.constrained: 1.0
    # 1: penalise the deviation from nominal inverse dynamics; range [0, 1]
    gains.gpc.feedforward: 1.0
    # torque increment limit per prediction step [N m] (0: off); range [0, inf]
    gains.gpc.increment_limit: 0.0
    # OSQP iteration cap; range [10, 100000]
    gains.gpc.qp_max_iter: 4000.0
    # position gain (omega^2) per axis (3,) [1/s^2] (3 entries); range [0, 1e+07]
    gains.idc.kp: [3600.0, 3600.0, 3600.0]
    # rate gain (2 zeta omega) per axis (3,) [1/s] (3 entries); range [0, 10000]
    gains.idc.kd: [120.0, 120.0, 120.0]
    # integral gain per axis (3,) [1/s^3] (0: none, as in the paper) (3 entries); range [0, 1e+09]
    gains.idc.ki: [0.0, 0.0, 0.0]
    # anti-windup tracking time constant [s]; range [0.0001, 10]
    gains.idc.tt: 0.02
    # drive-space position gain (omega^2) [1/s^2]; range [0, 1e+07]
    gains.pd_computed_torque.kp: 3600.0
    # drive-space rate gain (2 zeta omega) [1/s]; range [0, 10000]
    gains.pd_computed_torque.kd: 120.0
    # platform position gain (3,) [N/m, N/m, N m/rad] (3 entries); range [0, 1e+08]
    gains.pid_cartesian.kp: [12000.0, 12000.0, 100.0]
    # platform integral gain (3,) [N/(m s), N/(m s), N m/(rad s)] (3 entries); range [0, 1e+10]
    gains.pid_cartesian.ki: [100000.0, 100000.0, 800.0]
    # platform rate gain (3,) [N s/m, N s/m, N m s/rad] (3 entries); range [0, 1e+06]
    gains.pid_cartesian.kd: [300.0, 300.0, 2.5]
    # anti-windup tracking time constant [s]; range [0.0001, 10]
    gains.pid_cartesian.tt: 0.02
    # drive position gain [N m/rad]; range [0, 1e+06]
    gains.pid_joint.kp: 400.0
    # drive integral gain [N m/(rad s)]; range [0, 1e+08]
    gains.pid_joint.ki: 4000.0
    # drive rate gain [N m s/rad]; range [0, 10000]
    gains.pid_joint.kd: 10.0
    # anti-windup tracking time constant [s]; range [0.0001, 10]
    gains.pid_joint.tt: 0.02
    # drive position gain [N m/rad]; range [0, 1e+06]
    gains.pid_joint_projected.kp: 400.0
    # drive integral gain [N m/(rad s)]; range [0, 1e+08]
    gains.pid_joint_projected.ki: 4000.0
    # drive rate gain [N m s/rad]; range [0, 10000]
    gains.pid_joint_projected.kd: 10.0
    # anti-windup tracking time constant [s]; range [0.0001, 10]
    gains.pid_joint_projected.tt: 0.02
    # sliding surface slope (3,) [1/s] (3 entries); range [0, 10000]
    gains.smc.lambda: [40.0, 40.0, 40.0]
    # reaching acceleration (3,) [m/s^2, m/s^2, rad/s^2] (3 entries); range [0, 1e+06]
    gains.smc.eta: [2.0, 2.0, 20.0]
    # boundary layer width (3,) [m/s, m/s, rad/s] (3 entries); range [1e-09, 1000]
    gains.smc.boundary: [0.022, 0.022, 0.22]
