# DBM parameters identified by optcar sysid (optcar_core 0.1.0) on 2026-12-18T17:06:05+00:00
# data: runs/experiments/cpu/adapt/ft-rs/real/mulch
#   1 segments, 9327 fit transitions (186.5 s); errors on held-out data (2250 transitions, 189 open-loop starts)
# prior: target; identified: wheel_time_constant, drive_constant, cornering_stiffness_front, cornering_stiffness_rear, rolling_resistance, drag_coefficient (the other fields are the prior's)
# fit: loss linear, converged after 9 evaluations (`ftol` termination condition is satisfied.)
# one-step RMSE (prior -> fit): v_long 0.07201 -> 0.07054 m/s, v_lat 0.05694 -> 0.06456 m/s, yaw_rate 0.05859 -> 0.0289 rad/s, position 0.01986 -> 0.01987 m
# 1-s open-loop RMSE (prior -> fit): position 0.1269 -> 0.04485 m, yaw 0.05316 -> 0.01723 rad, v_long 0.2615 -> 0.06498 m/s
# warnings: none
mass: 12.0
yaw_inertia: 0.8425
l_f: 0.27
l_r: 0.27
steer_max: 0.41
wheel_speed_min: -2.0
wheel_speed_max: 8.0
wheel_time_constant: 0.26562881500268554
drive_constant: 19.188719588443924
cornering_stiffness_front: 86.0310578869747
cornering_stiffness_rear: 102.1882769224912
rolling_resistance: 11.763988784778418
drag_coefficient: 0.41730446081160016
