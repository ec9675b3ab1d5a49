# DBM parameters identified by optcar sysid (optcar_core 0.1.0) on 2026-12-25T10:26:28+00:00
# data: runs/experiments/cpu/adapt/ft-rs/real/gravel
#   1 segments, 9367 fit transitions (187.3 s); errors on held-out data (2250 transitions, 189 open-loop starts)
# prior: target; identified: wheel_time_constant, drive_constant, cornering_stiffness_front, cornering_stiffness_rear, rolling_resistance, drag_coefficient (the other fields are the prior's)
# fit: loss linear, converged after 7 evaluations (`ftol` termination condition is satisfied.)
# command delay: 4 steps (0.080 s; identified: 1-s open-loop position RMSE by delay 0 0.06431, 1 0.05684, 2 0.05034, 3 0.04596, 4 0.04539, 5 0.05661, 6 0.07151, 7 0.0677, 8 0.08621)
# one-step RMSE (prior -> fit): v_long 0.07141 -> 0.07157 m/s, v_lat 0.05789 -> 0.06101 m/s, yaw_rate 0.03444 -> 0.02835 rad/s, position 0.01966 -> 0.01966 m
# 1-s open-loop RMSE (prior -> fit): position 0.07536 -> 0.04539 m, yaw 0.03124 -> 0.01188 rad, v_long 0.1497 -> 0.1006 m/s
# warnings: none
mass: 12.0
yaw_inertia: 0.8425
l_f: 0.27
l_r: 0.27
steer_max: 0.41
wheel_speed_min: -2.0
wheel_speed_max: 8.0
wheel_time_constant: 0.1280085949334687
drive_constant: 15.534751620831443
cornering_stiffness_front: 232.84171256276355
cornering_stiffness_rear: 269.54902261978975
rolling_resistance: 6.778536392962569
drag_coefficient: 0.35833094231950846
command_delay_steps: 4
