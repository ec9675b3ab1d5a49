# Overlay for the ESC and servo calibration (docs/deployment.md, section 3). Pass it after vehicle.yaml:
#   pwm_output --ros-args --params-file vehicle.yaml --params-file calibrate.yaml
# A later params file overrides an earlier one; `-p mode:=calibrate` would not, because node-specific
# entries in a params file win over command-line ones.
# The sweep starts with the first state after ~/engage (deadman held, as in drive mode); releasing the
# deadman aborts it to neutral, with the samples so far written.
pwm_output:
  ros__parameters:
    mode: calibrate
    calibration:
      output: /data/calibration
