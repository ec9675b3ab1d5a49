# DBM parameters identified by optcar sysid (optcar_core 0.1.0) on 2026-12-25T10:26:35+00:00
# data: runs/experiments/cpu/adapt/ft-rs/real/mulch
#   1 segments, 9327 fit transitions (186.5 s); errors on held-out data (2250 transitions, 189 open-loop starts)
# prior: target; identified: wheel_time_constant, drive_constant, cornering_stiffness_front, cornering_stiffness_rear, rolling_resistance, drag_coefficient (the other fields are the prior's)
# fit: loss linear, converged after 10 evaluations (`ftol` termination condition is satisfied.)
# command delay: 4 steps (0.080 s; identified: 1-s open-loop position RMSE by delay 0 0.04485, 1 0.03977, 2 0.03537, 3 0.0326, 4 0.03199, 5 0.03392, 6 0.03655, 7 0.03914, 8 0.04428)
# one-step RMSE (prior -> fit): v_long 0.07205 -> 0.0707 m/s, v_lat 0.05536 -> 0.05845 m/s, yaw_rate 0.03205 -> 0.02732 rad/s, position 0.01987 -> 0.01987 m
# 1-s open-loop RMSE (prior -> fit): position 0.1199 -> 0.03199 m, yaw 0.03327 -> 0.008958 rad, v_long 0.2609 -> 0.06697 m/s
# warnings: none
mass: 12.0
yaw_inertia: 0.8425
l_f: 0.27
l_r: 0.27
steer_max: 0.41
wheel_speed_min: -2.0
wheel_speed_max: 8.0
wheel_time_constant: 0.1137196564184002
drive_constant: 15.838640156312564
cornering_stiffness_front: 220.12192904859722
cornering_stiffness_rear: 241.60218036575966
rolling_resistance: 10.067158718347128
drag_coefficient: 0.3294841652396525
command_delay_steps: 4
