# The default Delta 3-PRS plant: the default Delta robot plus seeded deviations that respect
# the calibration datum (the column positions stay exact). The simulator integrates this;
# controllers only know the nominal file.
mechanism: delta_3prs
nominal: default              # or a Delta robot YAML path, relative to this file
seed: 1
deviations:
  geometry_sigma: 3.0e-4      # std of every platform-joint position and bar length [m]
  encoder_offset_sigma: 1.0e-4  # std of the encoder offsets [m]
  friction_sigma: 0.0         # relative std of the true friction coefficients
encoders:
  noise_sigma: 0.0            # [m]
  quantize: true              # readings in whole counts (encoders.resolution of the robot, 1 um)
velocity_source: "true"       # "true" or "differenced" (from successive readings)
faults: []                    # e.g. [{drive: 2, time: 1.5}]: that drive delivers no force from then
torque_resolution: 0.0        # [N] the drives deliver their command rounded to this step (0: exactly)
