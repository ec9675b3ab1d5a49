# A probe, not a named scale: the cpu scale with the FT-RS synthetic speeds capped at 4 m/s
# (docs/results.md, "Probes"): does the DBM's fast synthetic driving, with tires that never slide,
# cost FT-RS its 6 m/s tracking?
name: cpu-synth-below-4
description: the cpu scale with FT-RS synthetic speed profiles up to 4 m/s instead of 8 (a probe)
corpus: {vehicles: 2000, seconds: 20.0, seed: 0}
pretrain: {optcar_epochs: 5, anycar_epochs: 6, ikd_epochs: 4, windows_per_epoch: 32768, batch_size: 512}
collect: {minutes: 5.0, specialist_minutes: 30.0, seed: 1}
finetune: {epochs: 4, windows_per_epoch: 16384, batch_size: 512, synth_windows: 25000, synth_max_speed: 4.0}
table1: {terrains: [road, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [4.0, 6.0], repeats: 1, seconds: 15.0, samples: 128}
context: {terrains: [road, gravel, grass, mulch, wet_grass_slope, vegetation_dirt, cart_pulling], speeds: [2.0, 4.0], seconds: 10.0, samples: 64, stride: 10}
