# DBM parameters identified by optcar sysid (optcar_core 0.1.0) on 2026-12-18T17:04:10+00:00
# data: runs/experiments/cpu/adapt/ft-rs/real/grass
#   1 segments, 9399 fit transitions (188.0 s); errors on held-out data (2250 transitions, 189 open-loop starts)
# prior: target; identified: wheel_time_constant, drive_constant, cornering_stiffness_front, cornering_stiffness_rear, rolling_resistance, drag_coefficient (the other fields are the prior's)
# fit: loss linear, converged after 8 evaluations (`ftol` termination condition is satisfied.)
# one-step RMSE (prior -> fit): v_long 0.06975 -> 0.06905 m/s, v_lat 0.0589 -> 0.06645 m/s, yaw_rate 0.06599 -> 0.02948 rad/s, position 0.01959 -> 0.01961 m
# 1-s open-loop RMSE (prior -> fit): position 0.09547 -> 0.08932 m, yaw 0.05643 -> 0.02735 rad, v_long 0.1519 -> 0.1277 m/s
# warnings: none
mass: 12.0
yaw_inertia: 0.8425
l_f: 0.27
l_r: 0.27
steer_max: 0.41
wheel_speed_min: -2.0
wheel_speed_max: 8.0
wheel_time_constant: 0.5561790425573132
drive_constant: 40.59547300579452
cornering_stiffness_front: 102.04476849926203
cornering_stiffness_rear: 138.57974463134553
rolling_resistance: 18.800793546207316
drag_coefficient: 0.421673031976305
