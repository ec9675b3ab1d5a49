# Road with a towed cart: the paper's out-of-distribution "Cart Pulling" condition. The plant uses a
# reduced model of the cart (rigid hitch: added mass, added yaw inertia m_c l_h^2, a tongue load on
# the vehicle's tires and the cart's own rolling drag); see docs/physics.md.
name: cart_pulling
description: dry road with a towed cart
mu: 1.0
rolling_resistance: 0.0
stiffness_scale: 1.0
slope:
  grade: 0.0
  uphill_heading: 0.0
patches: []
cart:
  mass: 6.0                  # kg
  hitch_distance: 0.55       # m behind the vehicle's CoM
  tongue_load_fraction: 0.15 # of the cart's weight, carried by the vehicle
  rolling_resistance: 0.04   # the cart wheels' coefficient
