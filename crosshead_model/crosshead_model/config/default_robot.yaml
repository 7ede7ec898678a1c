# The default Crosshead (DESIGN.md §4): a representative laboratory-scale model.
# SI units and radians; arrays in drive order 1..4.
mechanism: crosshead
geometry:
  base_x: [-0.35, 0.35, 0.35, -0.35]        # drive pivots A_i [m]
  base_y: [-0.35, -0.35, 0.35, 0.35]
  outer_length: [0.30, 0.30, 0.30, 0.30]    # drive (outer) arm [m]
  inner_length: [0.35, 0.35, 0.35, 0.35]    # passive (inner) arm [m]
  platform_x: [-0.10, 0.0, 0.10, 0.0]       # attachment points B_i in the platform frame [m]
  platform_y: [0.0, -0.10, 0.0, 0.10]
  encoder_offset: [0.0, 0.0, 0.0, 0.0]      # encoder reading minus true arm angle [rad]
  elbow: [-1, -1, -1, -1]                   # assembly mode: side of the elbow, fixed
inertia:
  outer_arm_mass: 0.6        # [kg], uniform rod
  inner_arm_mass: 0.4        # [kg], uniform rod
  platform_mass: 1.2         # [kg]
  platform_inertia: 4.0e-3   # [kg m^2] about the platform origin
  rotor_inertia: 2.0e-3      # reflected rotor and gear inertia per drive [kg m^2]
drives:
  torque_limit: 15.0         # |u| <= [N m]
  viscous: 0.02              # [N m s/rad]
  coulomb: 0.05              # [N m]
  coulomb_smoothing: 0.01    # tanh width of the Coulomb term [rad/s]
encoders:
  counts_per_rev: 262144     # 2^18
gravity: [0.0, 0.0]          # in the plane of motion [m/s^2]; horizontal table by default
