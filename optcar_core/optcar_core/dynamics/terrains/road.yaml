# Dry, high-friction asphalt, flat: the paper's "Road" condition (17 m figure-8).
name: road
description: dry high-mu asphalt, flat
mu: 1.0                      # peak friction coefficient
rolling_resistance: 0.0      # extra over the vehicle's own coefficient
stiffness_scale: 1.0         # tire slip stiffness multiplier
slope:
  grade: 0.0                 # rad
  uphill_heading: 0.0        # rad, world heading of the uphill direction
patches: []
cart: null
