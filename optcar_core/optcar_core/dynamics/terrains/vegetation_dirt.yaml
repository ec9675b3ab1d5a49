# Vegetation and dirt: the paper's slip-diverse "Vegetation + Dirt" condition (30 m figure-8, which
# spans about x in [-15, 15] m and y in [-8, 8] m). A loose-dirt base with patches of vegetation
# (low mu, high rolling resistance), hard-packed tracks (high mu) and sand (low mu, draggy).
# Where patches overlap, the one listed last wins.
name: vegetation_dirt
description: loose dirt with vegetation, hard-packed and sandy patches (mu 0.35 to 0.9)
mu: 0.6
rolling_resistance: 0.05
stiffness_scale: 0.7
slope:
  grade: 0.0
  uphill_heading: 0.0
patches:
  - rect: [-16.0, -2.0, 16.0, 2.0]       # hard-packed track across the middle
    mu: 0.9
    rolling_resistance: 0.02
  - circle: [-11.0, 3.5, 3.0]            # tall grass
    mu: 0.4
    rolling_resistance: 0.12
  - circle: [11.5, -3.0, 2.5]            # tall grass
    mu: 0.4
    rolling_resistance: 0.12
  - circle: [6.0, 5.0, 2.0]              # dense brush
    mu: 0.35
    rolling_resistance: 0.15
  - rect: [-8.0, -8.0, -3.0, -4.5]       # sand
    mu: 0.45
    rolling_resistance: 0.1
  - circle: [-2.0, 0.0, 1.5]             # wet mud hole on the track
    mu: 0.35
    rolling_resistance: 0.1
  - rect: [12.0, 2.0, 16.0, 6.0]         # packed gravel
    mu: 0.75
