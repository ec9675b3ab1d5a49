# Wood-chip mulch: one of the paper's fine-tuning terrains, not a test terrain. Soft and deep: low
# slip stiffness and high rolling resistance, with thinner and thicker beds.
name: mulch
description: wood-chip mulch, soft and draggy (mu 0.45 to 0.65)
mu: 0.55
rolling_resistance: 0.08
stiffness_scale: 0.65
slope:
  grade: 0.0
  uphill_heading: 0.0
patches:
  - rect: [-10.0, -6.0, -2.0, 0.0]       # thin bed over packed soil
    mu: 0.65
    rolling_resistance: 0.05
  - circle: [8.0, -2.0, 3.5]             # deep bed
    mu: 0.45
    rolling_resistance: 0.14
cart: null
