# DBM parameters identified by optcar sysid (optcar_core 0.1.0) on 2026-12-18T17:05:09+00:00
# data: runs/experiments/cpu/adapt/ft-rs/real/gravel
#   1 segments, 9367 fit transitions (187.3 s); errors on held-out data (2250 transitions, 189 open-loop starts)
# prior: target; identified: wheel_time_constant, drive_constant, cornering_stiffness_front, cornering_stiffness_rear, rolling_resistance, drag_coefficient (the other fields are the prior's)
# fit: loss linear, converged after 9 evaluations (`ftol` termination condition is satisfied.)
# one-step RMSE (prior -> fit): v_long 0.07163 -> 0.07084 m/s, v_lat 0.05986 -> 0.06762 m/s, yaw_rate 0.07194 -> 0.0303 rad/s, position 0.01965 -> 0.01966 m
# 1-s open-loop RMSE (prior -> fit): position 0.09136 -> 0.06431 m, yaw 0.05465 -> 0.02089 rad, v_long 0.1602 -> 0.08913 m/s
# warnings: none
mass: 12.0
yaw_inertia: 0.8425
l_f: 0.27
l_r: 0.27
steer_max: 0.41
wheel_speed_min: -2.0
wheel_speed_max: 8.0
wheel_time_constant: 0.4973962572034281
drive_constant: 30.814211036993527
cornering_stiffness_front: 83.39530124199413
cornering_stiffness_rear: 114.13373032477512
rolling_resistance: 12.957532066326976
drag_coefficient: 0.5859511429706407
