# Wet grass on a uniform slope: the paper's "Wet Grass + Slope" condition (30 m figure-8).
# Low friction saturates the tires early; the soft turf lowers their slip stiffness and adds drag.
name: wet_grass_slope
description: wet grass, low mu, on a 4 degree slope rising towards +y
mu: 0.45
rolling_resistance: 0.03
stiffness_scale: 0.8
slope:
  grade: 0.0698              # rad (4 degrees)
  uphill_heading: 1.5708     # rad (+y is uphill)
patches: []
cart: null
