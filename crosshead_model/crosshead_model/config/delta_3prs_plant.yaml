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
# Faults (DESIGN §10), none by default. An entry {kind, drive, time, duration, value}: drive
# 1..3, from time [s] for duration [s] (absent or empty: to the end); no kind = torque_loss.
#   torque_loss      the slider's drive delivers no force (the platform falls on that side)
#   torque_gain      it delivers value times its command (value required)
#   locked           a brake holds the slider with up to value [N] (default: its limit, 50 N)
#                    and slips beyond; its motor delivers nothing
#   encoder_freeze   its reading stops changing, its rate reads 0
#   encoder_jump     value [m] is added to its reading
#   encoder_noise    Gaussian noise of std value [m] on its reading (seeded by the seed)
#   encoder_dropout  no reading: NaN position and velocity
# e.g. faults: [{drive: 2, time: 1.5}, {kind: encoder_jump, drive: 3, time: 2.0, value: 1.0e-4}]
faults: []
failed_effort: command        # what a torque_loss or locked drive reports: command or zero
torque_resolution: 0.0        # [N] the drives deliver their command rounded to this step (0: exactly)
