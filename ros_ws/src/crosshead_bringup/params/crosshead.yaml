# Parameters of every node of the suite (ros__parameters), for the launch file, docker compose
# and `ros2 run ... --params-file`. `crosshead run` writes the same keys per run (params.yaml
# in the run's folder). Each node documents all of its parameters; only the ones that matter
# for a run are set here. Nodes run in namespace /crosshead with sim time.
/crosshead/recorder_node:
  ros__parameters:
    use_sim_time: true
    output: crosshead_bag          # bag directory; must not exist or be empty
    discovery_period: 0.5          # [s] look for new topics this often
    compression: zstd

/crosshead/calibration_node:
  ros__parameters:
    use_sim_time: true
    mode: self                     # self: encoders only; external: plus ground_truth/pose
    estimate_period: 2.0           # [s]
    apply: true                    # set converged, better estimates on controller and planner
    target_nodes: [controller_node, planner_node]
    output_file: ""                # calibrated robot YAML ("" = none)

/crosshead/planner_node:
  ros__parameters:
    use_sim_time: true
    scenario: stadium
    start_time: 0.2                # absolute sim time the trajectory starts [s]
    period: 0.002
    torque_fraction: 0.0           # 0 = the scenario's (0.8; 1.0 for stadium_fast)

/crosshead/controller_node:
  ros__parameters:
    use_sim_time: true
    strategy: idc
    redundancy: min_norm
    period: 0.002
    publish_effort_commands: false

/crosshead/sim_node:
  ros__parameters:
    use_sim_time: true
    mode: lockstep                 # or free_run
    period: 0.002
    plant_file: ""                 # "" = the default plant
    seed: 1
    duration: 0.0                  # [s] sim time; 0 = until stopped
    wait_for_subscribers: 3        # controller, calibration and recorder before the first step
