# Dry, mown grass on a gentle slope: one of the paper's fine-tuning terrains, not a test terrain
# (the test terrain wet_grass_slope is wetter, slipperier and steeper).
name: grass
description: dry mown grass on a 2 degree slope rising towards -x (mu 0.6 to 0.75)
mu: 0.7
rolling_resistance: 0.04
stiffness_scale: 0.85
slope:
  grade: 0.0349              # rad (2 degrees)
  uphill_heading: 3.1416     # rad (-x is uphill)
patches:
  - circle: [-6.0, 2.0, 4.0]             # longer grass
    mu: 0.6
    rolling_resistance: 0.07
cart: null
