# Default parameters of sim_node (crosshead_sim), the same values the node declares.
#   sim_node --ros-args --params-file <this file>
# Ranges and meanings: docs/sim_node.md, or `ros2 param describe /crosshead/sim_node <name>`.
/**/sim_node:
  ros__parameters:
    autostart: true            # configure and activate at start (false: a bringup drives the lifecycle)
    period: 0.002              # control period Ts [s]; states are stamped k * Ts
    substeps: 0                # RK4 substeps per period; 0 = automatic
    mode: lockstep             # lockstep | free_run
    real_time_factor: 1.0      # free_run: sim seconds per wall second
    command_timeout: 0.5       # lockstep: re-publish the state after this wall time [s]
    stop_timeout: 10.0         # lockstep: give up after this wall time on one state [s]
    start_timeout: 0.0         # lockstep: give up when no controller answered at all [s]; 0 = never
    watchdog_timeout: 0.05     # free_run: a command older than this sim time -> zero torque [s]
    plant_file: ""             # plant YAML (it names its mechanism); "" = the default plant of mechanism
    mechanism: ""              # crosshead or delta_3prs; "" = the plant file's, or the Crosshead
    seed: -1                   # >= 0 overrides the plant file's seed
    initial_pose: [0.0, 0.0, 0.0]   # [x m, y m, psi rad]; also where reset returns to
    backend: simulated         # drive backend (crosshead_sim.backend.BACKENDS)
    duration: 0.0              # stop after this sim time and exit 0 [s]; 0 = run until stopped
    clock_period: 0.0          # least sim time between /clock messages [s]; 0 = every step
    publish_markers: true      # robot_markers for Foxglove / RViz
    marker_rate: 30.0          # robot_markers rate in sim time [Hz]
    diagnostics_period: 1.0    # /diagnostics period in wall time [s]
    # publish the first state only once joint_states has this many subscribers (the suite: 3)
    wait_for_subscribers: 0
    # with wait_for_subscribers: wall time to wait after they are there [s]
    start_delay: 0.5
    # lockstep: the longest wall time a node of horizon_nodes may hold a state [s]
    # (horizon_nodes, a string array, is unset by default: the sim waits for no node)
    horizon_timeout: 30.0
