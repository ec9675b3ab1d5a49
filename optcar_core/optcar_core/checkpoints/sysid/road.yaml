# the prior (target): the fit of road was worse in open loop
mass: 12.0
yaw_inertia: 0.8425
l_f: 0.27
l_r: 0.27
steer_max: 0.41
wheel_speed_min: -2.0
wheel_speed_max: 8.0
wheel_time_constant: 0.25
drive_constant: 25.0
cornering_stiffness_front: 400.0
cornering_stiffness_rear: 450.0
rolling_resistance: 6.0
drag_coefficient: 0.15
