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
# Faults (DESIGN §10), none by default. An entry {kind, drive, time, duration, value}: drive
# 1..4, from time [s] for duration [s] (absent or empty: to the end); no kind = torque_loss.
#   torque_loss      the drive free-wheels (delivers nothing)
#   torque_gain      it delivers value times its command (value required)
#   locked           a brake holds it with up to value [N m] (default: its limit, 15 N m) and
#                    slips beyond; its motor delivers nothing
#   encoder_freeze   its reading stops changing, its rate reads 0
#   encoder_jump     value [rad] is added to its reading
#   encoder_noise    Gaussian noise of std value [rad] on its reading (seeded by the seed)
#   encoder_dropout  no reading: NaN position and velocity
# e.g. faults: [{drive: 2, time: 1.5}, {kind: encoder_jump, drive: 3, time: 2.0, value: 0.01},
#               {kind: locked, drive: 1, time: 1.0, duration: 0.5, value: 5.0}]
faults: []
failed_effort: command        # what a torque_loss or locked drive reports: command or zero
torque_resolution: 0.0        # [N m] the drives deliver their command rounded to this step (0: exactly)
