# DBM parameters identified by optcar sysid (optcar_core 0.1.0) on 2026-12-25T10:26:40+00:00
# data: runs/experiments/cpu/adapt/ft-rs/real/road
#   1 segments, 9399 fit transitions (188.0 s); errors on held-out data (2250 transitions, 189 open-loop starts)
# prior: target; identified: wheel_time_constant, drive_constant, cornering_stiffness_front, cornering_stiffness_rear, rolling_resistance, drag_coefficient (the other fields are the prior's)
# fit: loss linear, converged after 8 evaluations (`ftol` termination condition is satisfied.)
# command delay: 5 steps (0.100 s; identified: 1-s open-loop position RMSE by delay 0 0.08798, 1 0.07142, 2 0.05537, 3 0.0414, 4 0.0325, 5 0.03179, 6 0.03761, 7 0.04867, 8 0.103)
# one-step RMSE (prior -> fit): v_long 0.06727 -> 0.06587 m/s, v_lat 0.05855 -> 0.05865 m/s, yaw_rate 0.03104 -> 0.03129 rad/s, position 0.0207 -> 0.0207 m
# 1-s open-loop RMSE (prior -> fit): position 0.03307 -> 0.03179 m, yaw 0.01895 -> 0.0175 rad, v_long 0.06171 -> 0.06099 m/s
# warnings: none
mass: 12.0
yaw_inertia: 0.8425
l_f: 0.27
l_r: 0.27
steer_max: 0.41
wheel_speed_min: -2.0
wheel_speed_max: 8.0
wheel_time_constant: 0.5272319482055052
drive_constant: 51.79201932893902
cornering_stiffness_front: 369.0095192715604
cornering_stiffness_rear: 465.5390119678157
rolling_resistance: 14.323060793618048
drag_coefficient: 0.40997526703834175
command_delay_steps: 5
