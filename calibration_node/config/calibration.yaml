# Parameters of calibration_node (crosshead_calibration). Every key is declared by the node
# with a description and range (`ros2 param describe /crosshead/calibration_node <name>`).
# "sim time" is counted in the stamps of joint_states, never on a clock of the node.
calibration_node:
  ros__parameters:
    robot_file: ""               # robot YAML the suite runs with (it names its mechanism; '' = default robot)
    mechanism: ""                # crosshead, delta_3prs; '' = the robot file's, or the Crosshead
    mode: self                   # self: encoders only (a robot without a redundant drive runs external);
                                 # external: plus ground_truth/pose
    external:
      position_sigma: 1.0e-5     # std of the external position measurement [m]
      angle_sigma: 1.0e-4        # std of the external angle measurement [rad]
      add_noise: false           # add that noise to ground_truth/pose (simulated tracker)
      noise_seed: 0              # seed of that noise (a sample's noise depends on seed and stamp only)
    sample:
      min_step: 5.0e-4           # least drive motion between kept samples [rad, or m for linear drives]
    estimate_period: 2.0         # sim time between solves [s]
    final_time: 0.0              # sim time of the final solve with every sample [s]; 0 = at shutdown
    apply_delay: 1.0             # an adopted estimate applies from its batch's closing stamp + this [s sim time]
    max_stamp_jump: 10.0         # larger steps between successive stamps are refused [s sim time]
    min_samples: 1000            # fit samples before convergence can be declared
    max_samples: 20000           # raw samples kept; older ones are folded into the information
    holdout_every: 5             # every 5th kept sample is held out
    prior_sigma: 3.0e-4          # manufacturing tolerance [m] (offsets as arc lengths)
    eccentricity_terms: false    # also estimate each encoder's eccentricity (36 parameters; the Crosshead; read-only)
    eccentricity_sigma: 1.0e-3   # prior std of an eccentricity term [rad]
    truncation_ratio: 1.0        # identified when std < ratio x prior_sigma
    huber_threshold: 2.5         # [robust scales]
    reject_threshold: 8.0        # outliers beyond [robust scales]
    convergence:
      change_threshold: 0.5      # RMS change between solves [std]
      holdout_tolerance: 0.05    # relative change of the held-out error
      required: 2                # consecutive stable solves
    apply: true                  # set a converged, better estimate on the target nodes
    target_nodes: [controller_node, planner_node]
    apply_min_improvement: 0.05  # held-out error 5 % below the current model's, or no higher with stds 5 % smaller
    output_file: ""              # calibrated robot YAML ('' = none)
    diagnostics_period: 1.0      # [s wall]
    solver_process: false        # solves in a child process (crosshead run --single-process sets it); read-only
