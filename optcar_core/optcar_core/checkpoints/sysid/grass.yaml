# DBM parameters identified by optcar sysid (optcar_core 0.1.0) on 2026-12-25T10:26:23+00:00
# data: runs/experiments/cpu/adapt/ft-rs/real/grass
#   1 segments, 9399 fit transitions (188.0 s); errors on held-out data (2250 transitions, 189 open-loop starts)
# prior: target; identified: wheel_time_constant, drive_constant, cornering_stiffness_front, cornering_stiffness_rear, rolling_resistance, drag_coefficient (the other fields are the prior's)
# fit: loss linear, converged after 7 evaluations (`ftol` termination condition is satisfied.)
# command delay: 6 steps (0.120 s; identified: 1-s open-loop position RMSE by delay 0 0.08932, 1 0.07945, 2 0.07015, 3 0.06212, 4 0.05711, 5 0.05549, 6 0.05548, 7 0.05987, 8 0.09863)
# one-step RMSE (prior -> fit): v_long 0.06979 -> 0.0698 m/s, v_lat 0.05695 -> 0.05659 m/s, yaw_rate 0.02939 -> 0.02901 rad/s, position 0.0196 -> 0.0196 m
# 1-s open-loop RMSE (prior -> fit): position 0.07331 -> 0.05548 m, yaw 0.02146 -> 0.01347 rad, v_long 0.1528 -> 0.1162 m/s
# warnings: none
mass: 12.0
yaw_inertia: 0.8425
l_f: 0.27
l_r: 0.27
steer_max: 0.41
wheel_speed_min: -2.0
wheel_speed_max: 8.0
wheel_time_constant: 0.2177911207169331
drive_constant: 18.18689903431517
cornering_stiffness_front: 428.61807784029827
cornering_stiffness_rear: 502.92027108767417
rolling_resistance: 7.858450684140667
drag_coefficient: 0.30461463320896764
command_delay_steps: 6
