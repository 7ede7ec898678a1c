# The default plant (DESIGN §4): the default robot plus seeded deviations that respect the
# calibration datum. The simulator integrates this; controllers only know the nominal file.
mechanism: crosshead
nominal: default              # or a robot YAML path, relative to this file
seed: 1
deviations:
  geometry_sigma: 3.0e-4      # std of every length and position [m]
  encoder_offset_sigma: 1.0e-3  # std of the encoder offsets [rad]
  friction_sigma: 0.0         # relative std of the true friction coefficients
encoders:
  noise_sigma: 0.0            # [rad]
  quantize: true              # readings in whole counts (2^18 per revolution)
  eccentricity: 0.0           # unmodelled once-per-revolution reading error [rad]
velocity_source: "true"       # "true" or "differenced" (from successive readings)
faults: []                    # e.g. [{drive: 2, time: 1.5}]: that drive delivers no torque from then
torque_resolution: 0.0        # [N m] the drives deliver their command rounded to this step (0: exactly)
