# The stadium of DESIGN §9 as a path file (the same motion as the `stadium` preset).
# Run it with: planner_node --ros-args -p path_file:=<this file>
name: stadium_file
description: stadium path from a file, 2 laps, psi = 0.3 sin(2 pi s / L)
start: [0.0, 0.0, 0.0]
approach:
  - line: {to: [-0.05, -0.05]}
segments:
  - line: {to: [0.05, -0.05], psi: {sine: {amplitude: 0.3, wavelength: lap}}}
  - arc: {centre: [0.05, 0.0], angle: 3.141592653589793, psi: {sine: {amplitude: 0.3, wavelength: lap}}}
  - line: {to: [-0.05, 0.05], psi: {sine: {amplitude: 0.3, wavelength: lap}}}
  - arc: {centre: [-0.05, 0.0], angle: 3.141592653589793, psi: {sine: {amplitude: 0.3, wavelength: lap}}}
laps: 2
hold: 0.5
limits: {v_max: 0.4, a_max: 4.0, j_max: 100.0, omega_max: 3.0, alpha_max: 30.0}
torque_fraction: 0.8
