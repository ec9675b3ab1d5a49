# OptCar target vehicle: a 1/5-scale off-road car (about 0.8 m x 0.45 m, 12 kg with the Jetson).
# Keys are the fields of optcar_core.dynamics.dbm.DBMParams; system identification writes the same keys.
# The comment after each value is its source, as in the paper's Table (appendix C):
#   measured     - directly measured on the platform
#   approximated - approximated from vehicle geometry
#   assumed      - assumed by symmetry
#   limit        - a platform-imposed limit
#   identified   - a prior here; identified per terrain by least squares (optcar sysid)
mass: 12.0                        # measured [kg]
yaw_inertia: 0.8425               # approximated [kg m^2]: m (l^2 + b^2) / 12 with l = 0.80 m, b = 0.45 m
l_f: 0.27                         # assumed [m]: half of the 0.54 m wheelbase
l_r: 0.27                         # assumed [m]
steer_max: 0.41                   # limit [rad]
wheel_speed_min: -2.0             # limit [m/s]
wheel_speed_max: 8.0              # limit [m/s]
wheel_time_constant: 0.25         # identified [s]
drive_constant: 25.0              # identified [N s/m]
cornering_stiffness_front: 400.0  # identified [N/rad]
cornering_stiffness_rear: 450.0   # identified [N/rad]
rolling_resistance: 6.0           # identified [N]
drag_coefficient: 0.15            # identified [N s^2/m^2]
