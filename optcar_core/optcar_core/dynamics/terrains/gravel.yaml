# Loose gravel: one of the paper's fine-tuning terrains (section 4.3), not a test terrain. The stones
# roll under the tires: lower peak friction and slip stiffness than the road, some extra drag, with
# packed tracks and deeper loose gravel in patches.
name: gravel
description: loose gravel with packed tracks and deep patches (mu 0.5 to 0.8)
mu: 0.65
rolling_resistance: 0.04
stiffness_scale: 0.75
slope:
  grade: 0.0
  uphill_heading: 0.0
patches:
  - rect: [-14.0, -1.5, 14.0, 1.5]       # packed track
    mu: 0.8
    rolling_resistance: 0.02
  - circle: [7.0, 4.0, 3.0]              # deep loose gravel
    mu: 0.5
    rolling_resistance: 0.08
  - circle: [-7.0, -4.0, 2.5]            # deep loose gravel
    mu: 0.5
    rolling_resistance: 0.08
cart: null
