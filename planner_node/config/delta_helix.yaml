# A helix for the linear Delta 3-PRS (robot file crosshead_model/config/delta_3prs_robot.yaml):
# from home (0, 0, 0.10) down a ramp to (0.03, 0, 0.09), then one turn of radius 0.03 m about
# the axis rising to z = 0.12 m. The key z is the Delta's third task coordinate.
name: delta_helix_file
mechanism: delta_3prs
approach:
  - line: {to: [0.03, 0.0], z: {ramp: {to: 0.09}}}
segments:
  - arc: {centre: [0.0, 0.0], angle: 6.283185307179586, z: {ramp: {to: 0.12}}}
laps: 1
hold: 0.5
limits: {v_max: 0.3, a_max: 3.0, j_max: 100.0, omega_max: 0.3, alpha_max: 3.0}
torque_fraction: 0.8
