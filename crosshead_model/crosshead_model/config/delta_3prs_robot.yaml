# The default linear Delta 3-PRS (paper 002's robot, laboratory scale). SI units; arrays in
# drive order 1..3. Convention (crosshead_model.delta_3prs): z up, gravity along -z; three
# vertical columns at alpha_i = 90, 210, 330 degrees about z; drive position h_i = the slider's
# height on its column, up from the bottom of the stroke (encoder reading minus its offset);
# the platform hangs below the sliders and only translates, task pose (x, y, z) of its origin.
# Leg i closes the loop
#   (column_x_i - platform_x_i - x)^2 + (column_y_i - platform_y_i - y)^2 + (h_i - z)^2 = l_i^2
# with h_i - z > 0. Calibration datum: the column positions (column_x, column_y); with no
# redundant drive the readings alone cannot calibrate, an external pose measurement is needed.
mechanism: delta_3prs
geometry:
  # column axis of each slider, R (cos alpha_i, sin alpha_i) with R = 0.20 m [m]
  column_x: [0.0, -0.17320508075688773, 0.17320508075688773]
  column_y: [0.2, -0.1, -0.1]
  # platform joint of each bar in the platform frame, r (cos alpha_i, sin alpha_i), r = 0.05 m [m]
  platform_x: [0.0, -0.04330127018922193, 0.04330127018922193]
  platform_y: [0.05, -0.025, -0.025]
  # bar length l_i, slider joint to platform joint (h_i - z = 0.200 m at the centre) [m]
  bar_length: [0.25, 0.25, 0.25]
  # encoder reading minus the true slider height h_i [m]
  encoder_offset: [0.0, 0.0, 0.0]
inertia:
  slider_mass: 0.5           # m1, each slider and its carriage [kg]
  bar_mass: 0.2              # m2, each bar (parallelogram), half lumped to its slider, half to the platform [kg]
  platform_mass: 0.4         # mp, the moving platform [kg]
drives:
  force_limit: 50.0          # |u_i| <= [N]
  viscous: 5.0               # [N s/m]
  coulomb: 1.0               # [N], applied as coulomb * tanh(v / coulomb_smoothing)
  coulomb_smoothing: 0.01    # tanh width of the Coulomb term [m/s]
  stroke: [0.0, 0.40]        # slider travel h_min, h_max on every column [m]
encoders:
  resolution: 1.0e-6         # one count of the linear encoders [m]
gravity: [0.0, 0.0, -9.81]   # [m/s^2]
home_pose: [0.0, 0.0, 0.10]  # (x, y, z) [m], sliders at h = 0.30 m
workspace:                   # the task box [lower, upper] [m]
  x: [-0.06, 0.06]
  y: [-0.06, 0.06]
  z: [0.0, 0.15]
  # smallest bar height h_i - z inside the workspace [m]: below it a bar is near horizontal
  # (at 0 it is, and its row of J grows as 1 / (h_i - z))
  min_bar_height: 0.025
